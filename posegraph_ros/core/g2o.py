"""Read and write 2D pose graphs in g2o (``VERTEX_SE2``/``EDGE_SE2``) and TORO format.

Supported lines (fields separated by white space, ``#`` starts a comment line):

* ``VERTEX_SE2 id x y theta`` / TORO ``VERTEX2 id x y theta``
* ``EDGE_SE2 i j dx dy dth I11 I12 I13 I22 I23 I33`` (upper triangle of the
  information of the g2o residual, order x, y, theta)
* TORO ``EDGE2 i j dx dy dth I11 I12 I22 I33 I13 I23``, information in frame i:
  converted with ``Omega_g2o = T^T Omega_toro T``, ``T = blockdiag(R(dth), 1)``
* ``EDGE_SE2_PRIOR id x y theta I11 I12 I13 I22 I23 I33`` (unary prior)
* ``FIX id [id ...]``: poses held constant by the solver

Edges stored j -> i (i > j) are kept as given: the residual works in either
direction. Other tags (``VERTEX_XY``, ``EQUIV``, ...) are skipped with one
warning per tag. Parsing is vectorized per tag; a per-line pass runs only to
locate an error.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_VERTEX_TAGS = ("VERTEX_SE2", "VERTEX2")
_EDGE_TAGS = ("EDGE_SE2", "EDGE2")
_PRIOR_TAG = "EDGE_SE2_PRIOR"
_FIX_TAG = "FIX"
_TORO_TAGS = ("VERTEX2", "EDGE2")
_G2O_TAGS = ("VERTEX_SE2", "EDGE_SE2", _PRIOR_TAG, _FIX_TAG)
# Number of fields after the tag.
_FIELD_COUNTS = {
    "VERTEX_SE2": 4,
    "VERTEX2": 4,
    "EDGE_SE2": 11,
    "EDGE2": 11,
    _PRIOR_TAG: 10,
}
# Positions of the upper-triangle entries (row, col) in each tag's info order.
_G2O_INFO_ORDER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_TORO_INFO_ORDER = ((0, 0), (0, 1), (1, 1), (2, 2), (0, 2), (1, 2))


class G2OFormatError(ValueError):
    """A graph file is malformed; the message names the file and 1-based line."""

    def __init__(self, path: str | Path, line: int | None, message: str) -> None:
        self.path = str(path)
        self.line = line
        where = f"{Path(path).name}:{line}" if line else Path(path).name
        super().__init__(f"{where}: {message}")


@dataclass
class G2OData:
    """A parsed graph file.

    Attributes:
        graph: poses in file order of the vertex lines (index k <-> ``ids[k]``),
            FIX'd poses marked in ``graph.fixed``.
        ids: ``(N,)`` int64 original vertex ids.
        has_vertices: False when the file has no vertex lines (poses were then
            initialized by chaining the odometry edges from (0, 0, 0)).
        fmt: ``"g2o"`` or ``"toro"``.
    """

    graph: PoseGraph
    ids: IntArray
    has_vertices: bool
    fmt: str


@dataclass
class _Lines:
    """All lines of one tag: 1-based line numbers and their fields (tag excluded)."""

    numbers: list[int]
    fields: list[list[str]]


# ------------------------------------------------------------------ reading
def _split_by_tag(path: Path) -> dict[str, _Lines]:
    """Group the non-comment lines of ``path`` by their first field."""
    groups: dict[str, _Lines] = defaultdict(lambda: _Lines([], []))
    with open(path, encoding="utf-8", errors="replace") as stream:
        for number, line in enumerate(stream, start=1):
            fields = line.split()
            if not fields or fields[0].startswith("#"):
                continue
            group = groups[fields[0]]
            group.numbers.append(number)
            group.fields.append(fields[1:])
    return groups


def _check_field_counts(path: Path, tag: str, lines: _Lines) -> None:
    """Raise on the first line of ``tag`` whose field count is wrong."""
    expected = _FIELD_COUNTS[tag]
    for number, fields in zip(lines.numbers, lines.fields, strict=True):
        if len(fields) != expected:
            raise G2OFormatError(
                path, number, f"{tag} expects {expected} fields after the tag, got {len(fields)}"
            )


def _parse_ids(path: Path, tag: str, numbers: list[int], columns: list[list[str]]) -> IntArray:
    """Parse integer id columns (``(K, C)`` strings) or raise naming the line."""
    try:
        return np.array(columns, dtype=np.int64).reshape(len(numbers), -1)
    except (ValueError, OverflowError):
        pass
    for number, row in zip(numbers, columns, strict=True):
        for text in row:
            try:
                int(text)
            except ValueError:
                raise G2OFormatError(path, number, f"{tag} id {text!r} is not an integer") from None
    raise G2OFormatError(path, numbers[0], f"{tag} ids out of range")


def _parse_floats(path: Path, tag: str, numbers: list[int], columns: list[list[str]]) -> FloatArray:
    """Parse finite float columns (``(K, C)`` strings) or raise naming the line."""
    try:
        values = np.array(columns, dtype=np.float64).reshape(len(numbers), -1)
    except ValueError:
        values = _parse_floats_per_line(path, tag, numbers, columns)
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        bad = int(np.argmin(finite))
        raise G2OFormatError(path, numbers[bad], f"{tag} has a NaN or infinite value")
    return values


def _parse_floats_per_line(
    path: Path, tag: str, numbers: list[int], columns: list[list[str]]
) -> FloatArray:
    """Slow path: Python's float() line by line, to name the offending line."""
    rows = []
    for number, row in zip(numbers, columns, strict=True):
        try:
            rows.append([float(text) for text in row])
        except ValueError:
            bad = next(t for t in row if not _is_float(t))
            raise G2OFormatError(path, number, f"{tag} value {bad!r} is not a number") from None
    return np.array(rows, dtype=np.float64).reshape(len(numbers), -1)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _info_from_upper(upper: FloatArray, order: tuple[tuple[int, int], ...]) -> FloatArray:
    """Symmetric ``(K, 3, 3)`` matrices from ``(K, 6)`` upper-triangle entries."""
    info = np.empty((upper.shape[0], 3, 3))
    for column, (row, col) in enumerate(order):
        info[:, row, col] = upper[:, column]
        info[:, col, row] = upper[:, column]
    return info


def toro_to_g2o_information(info_toro: FloatArray, dtheta: FloatArray) -> FloatArray:
    """Express TORO information (frame i) as information of the g2o residual.

    The g2o residual's translation is ``R(dth)^T`` times TORO's, so
    ``Omega_g2o = T^T Omega_toro T`` with ``T = blockdiag(R(dth), 1)``.

    Args:
        info_toro: ``(K, 3, 3)`` information matrices as TORO stores them.
        dtheta: ``(K,)`` measured relative angles (rad).

    Returns:
        ``(K, 3, 3)`` information matrices for the g2o residual.
    """
    t = np.zeros((dtheta.shape[0], 3, 3))
    t[:, :2, :2] = se2.rot2(dtheta)
    t[:, 2, 2] = 1.0
    return np.einsum("kba,kbc,kcd->kad", t, info_toro, t)


def _check_positive_definite(
    path: Path, tag: str, numbers: list[int], info: FloatArray, semi: bool = False
) -> None:
    """Raise naming the first line whose information is not positive definite.

    ``semi``: semi-definite and not zero is enough (priors with unknown axes).
    """
    if info.shape[0] == 0:
        return
    # Huge entries can overflow to inf in the TORO rotation; eigvalsh needs finite input.
    finite = np.isfinite(info).all(axis=(1, 2))
    smallest = np.full(info.shape[0], np.nan)
    if finite.any():
        smallest[finite] = np.linalg.eigvalsh(info[finite])[:, 0]
    ok = smallest > 0.0
    if semi:
        scale = np.abs(info).max(axis=(1, 2))
        ok |= (smallest >= -1e-12 * scale) & (scale > 0.0)
    if not ok.all():
        bad = int(np.argmin(ok))
        raise G2OFormatError(
            path,
            numbers[bad],
            f"{tag} information is not positive definite (smallest eigenvalue {smallest[bad]:.3g})",
        )


def _keep_in_range_angles(theta: FloatArray) -> FloatArray:
    """Wrap only angles outside (-pi, pi], so in-range values stay bit-exact."""
    outside = (theta <= -np.pi) | (theta > np.pi)
    return np.where(outside, se2.wrap_angle(theta), theta)


@dataclass
class _Edges:
    """Relative or unary factors of a file, in file order."""

    numbers: list[int]
    ids: IntArray  # (K, 2) vertex ids (i, j); j == i for priors
    z_xyt: FloatArray  # (K, 3)
    info: FloatArray  # (K, 3, 3)
    is_prior: NDArray[np.bool_]  # (K,)


def _parse_edges(path: Path, groups: dict[str, _Lines], rotate_toro: bool) -> _Edges:
    """Parse every edge and prior line of the file into one set of arrays."""
    parts: list[_Edges] = []
    for tag in (*_EDGE_TAGS, _PRIOR_TAG):
        lines = groups.get(tag)
        if lines is None:
            continue
        _check_field_counts(path, tag, lines)
        n_ids = 1 if tag == _PRIOR_TAG else 2
        ids = _parse_ids(path, tag, lines.numbers, [f[:n_ids] for f in lines.fields])
        values = _parse_floats(path, tag, lines.numbers, [f[n_ids:] for f in lines.fields])
        z = values[:, :3]
        if tag == "EDGE2":
            info = _info_from_upper(values[:, 3:], _TORO_INFO_ORDER)
            if rotate_toro:
                info = toro_to_g2o_information(info, z[:, 2])
        else:
            info = _info_from_upper(values[:, 3:], _G2O_INFO_ORDER)
        _check_positive_definite(path, tag, lines.numbers, info, semi=tag == _PRIOR_TAG)
        if n_ids == 1:
            ids = np.repeat(ids, 2, axis=1)
        is_prior = np.full(len(lines.numbers), tag == _PRIOR_TAG)
        parts.append(_Edges(lines.numbers, ids, z, info, is_prior))
    if not parts:
        return _Edges(
            [], np.zeros((0, 2), np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, bool)
        )
    numbers = [n for p in parts for n in p.numbers]
    # Restore file order across tags so factor k is the k-th edge line.
    order = np.argsort(np.asarray(numbers), kind="stable")
    return _Edges(
        [numbers[k] for k in order],
        np.concatenate([p.ids for p in parts])[order],
        np.concatenate([p.z_xyt for p in parts])[order],
        np.concatenate([p.info for p in parts])[order],
        np.concatenate([p.is_prior for p in parts])[order],
    )


def _parse_vertices(
    path: Path, groups: dict[str, _Lines]
) -> tuple[list[int], IntArray, FloatArray]:
    """Parse vertex lines (both formats) in file order: line numbers, ids, poses."""
    numbers: list[int] = []
    ids_parts, pose_parts = [], []
    for tag in _VERTEX_TAGS:
        lines = groups.get(tag)
        if lines is None:
            continue
        _check_field_counts(path, tag, lines)
        ids_parts.append(_parse_ids(path, tag, lines.numbers, [f[:1] for f in lines.fields])[:, 0])
        pose_parts.append(_parse_floats(path, tag, lines.numbers, [f[1:] for f in lines.fields]))
        numbers.extend(lines.numbers)
    if not numbers:
        return [], np.zeros(0, np.int64), np.zeros((0, 3))
    order = np.argsort(np.asarray(numbers), kind="stable")
    ids = np.concatenate(ids_parts)[order]
    poses = np.concatenate(pose_parts)[order]
    numbers = [numbers[k] for k in order]
    _check_unique_ids(path, numbers, ids)
    return numbers, ids, poses


def _check_unique_ids(path: Path, numbers: list[int], ids: IntArray) -> None:
    """Raise naming the second line of the first duplicated vertex id."""
    _, first = np.unique(ids, return_index=True)
    if first.shape[0] == ids.shape[0]:
        return
    duplicate = np.ones(ids.shape[0], bool)
    duplicate[first] = False
    bad = int(np.argmax(duplicate))
    raise G2OFormatError(path, numbers[bad], f"duplicate vertex id {ids[bad]}")


def _map_ids(path: Path, tag: str, numbers: list[int], ids: IntArray, known: IntArray) -> IntArray:
    """Map vertex ids to pose indices (``known[k]`` is pose k); raise on unknown ids."""
    order = np.argsort(known, kind="stable")
    sorted_known = known[order]
    pos = np.clip(np.searchsorted(sorted_known, ids), 0, max(sorted_known.shape[0] - 1, 0))
    found = sorted_known[pos] == ids if sorted_known.shape[0] else np.zeros(ids.shape, bool)
    if not found.all():
        row = int(np.argmin(found.all(axis=1) if found.ndim == 2 else found))
        missing = ids[row][~found[row]][0] if found.ndim == 2 else ids[row]
        raise G2OFormatError(path, numbers[row], f"{tag} refers to unknown vertex id {missing}")
    return order[pos]


def _detect_format(path: Path, groups: dict[str, _Lines]) -> str:
    """Return "toro" or "g2o"; raise when a file mixes both."""
    toro = [n for t in _TORO_TAGS if t in groups for n in groups[t].numbers]
    g2o = [n for t in _G2O_TAGS if t in groups for n in groups[t].numbers]
    if toro and g2o:
        line = max(min(toro), min(g2o))
        raise G2OFormatError(path, line, "file mixes TORO (VERTEX2/EDGE2) and g2o tags")
    return "toro" if toro else "g2o"


def _warn_unknown_tags(path: Path, groups: dict[str, _Lines]) -> None:
    known = {*_FIELD_COUNTS, _FIX_TAG}
    for tag, lines in groups.items():
        if tag not in known:
            _LOG.warning(
                "%s: skipped %d '%s' line(s) (first at line %d): not a 2D pose-graph element",
                path.name,
                len(lines.numbers),
                tag,
                lines.numbers[0],
            )


def _fixed_indices(path: Path, groups: dict[str, _Lines], ids: IntArray) -> IntArray:
    """Pose indices named by FIX lines."""
    lines = groups.get(_FIX_TAG)
    if lines is None:
        return np.zeros(0, np.int64)
    numbers, columns = [], []
    for number, fields in zip(lines.numbers, lines.fields, strict=True):
        if not fields:
            raise G2OFormatError(path, number, "FIX expects at least one vertex id")
        numbers.extend([number] * len(fields))
        columns.extend([[f] for f in fields])
    fix_ids = _parse_ids(path, _FIX_TAG, numbers, columns)
    return _map_ids(path, _FIX_TAG, numbers, fix_ids, ids)[:, 0]


def _edge_kinds(idx: IntArray, is_prior: NDArray[np.bool_]) -> NDArray[np.int8]:
    """ODOMETRY for edges between consecutive poses (either direction), else LOOP/PRIOR."""
    kinds = np.where(np.abs(idx[:, 0] - idx[:, 1]) == 1, FactorKind.ODOMETRY, FactorKind.LOOP)
    return np.where(is_prior, FactorKind.PRIOR, kinds).astype(np.int8)


def read_graph(path: str | Path, rotate_toro_information: bool = True) -> G2OData:
    """Read a g2o or TORO 2D pose-graph file.

    Args:
        path: the file.
        rotate_toro_information: convert TORO information from frame i to the
            g2o residual's frame (the documented TORO convention). False keeps
            it as stored, as GTSAM's reader does; use that only to compare with
            GTSAM results on anisotropic TORO files.

    Returns:
        The graph (file's initial values, or the odometry chain from (0, 0, 0)
        when the file has no vertices), the original ids and the format.

    Raises:
        G2OFormatError: a malformed line (wrong field count, non-number,
            NaN/inf, unknown or duplicate vertex id, non-positive-definite
            information), or a vertex-less file whose odometry does not chain.
        OSError: the file cannot be read.
    """
    path = Path(path)
    groups = _split_by_tag(path)
    fmt = _detect_format(path, groups)
    _warn_unknown_tags(path, groups)
    _, ids, poses = _parse_vertices(path, groups)
    edges = _parse_edges(path, groups, rotate_toro_information)
    has_vertices = ids.shape[0] > 0
    if not has_vertices:
        if not edges.numbers:
            raise G2OFormatError(path, None, "no vertices and no edges")
        ids = np.unique(edges.ids)
        poses = np.zeros((ids.shape[0], 3))
    idx = _map_ids(path, "edge", edges.numbers, edges.ids, ids)

    graph = PoseGraph()
    graph.add_poses(poses)
    # add_poses wraps every angle; restoring in-range ones keeps the round trip exact.
    graph.set_poses(np.column_stack([poses[:, :2], _keep_in_range_angles(poses[:, 2])]))
    graph.add_factors(
        idx[:, 0], idx[:, 1], edges.z_xyt, edges.info, _edge_kinds(idx, edges.is_prior)
    )
    graph.set_fixed(_fixed_indices(path, groups, ids))
    if not has_vertices:
        try:
            graph.set_poses(odometry_chain(graph))
        except ValueError as err:
            raise G2OFormatError(path, None, f"cannot initialize without vertices: {err}") from None
    return G2OData(graph=graph, ids=ids, has_vertices=has_vertices, fmt=fmt)


# ---------------------------------------------------------------- odometry
def odometry_chain(graph: PoseGraph, start_xyt: FloatArray | None = None) -> FloatArray:
    """Poses obtained by composing the sequential edges k-1 -> k.

    For each pose k >= 1 the first relative factor (file order) between k-1
    and k is used, inverted when stored k -> k-1.

    Args:
        graph: the graph; its factor arrays are read, nothing is modified.
        start_xyt: ``(3,)`` pose of index 0; defaults to its current value.

    Returns:
        ``(N, 3)`` chained poses, theta wrapped.

    Raises:
        ValueError: some pose k has no factor linking it to k-1.
    """
    n = graph.num_poses
    start = graph.poses_xyt[0].copy() if start_xyt is None else np.asarray(start_xyt, float)
    if n == 0:
        return np.zeros((0, 3))
    fi, fj = graph.factor_i, graph.factor_j
    link = (np.abs(fi - fj) == 1) & (graph.factor_kind != FactorKind.PRIOR)
    newer = np.maximum(fi, fj)[link]
    k_found, first = np.unique(newer, return_index=True)
    if k_found.shape[0] != n - 1:
        have = np.zeros(n, bool)
        have[k_found] = True
        have[0] = True
        raise ValueError(
            f"no edge between poses {int(np.argmin(have)) - 1} and {int(np.argmin(have))}"
        )
    z = graph.factor_z_xyt[link][first]
    backwards = fi[link][first] > fj[link][first]
    z[backwards] = se2.inverse(z[backwards])
    return compose_chain(start, z)


def compose_chain(start_xyt: FloatArray, steps_xyt: FloatArray) -> FloatArray:
    """Poses ``start * steps[0] * ... * steps[k-1]`` for every k, vectorized.

    Args:
        start_xyt: ``(3,)`` first pose.
        steps_xyt: ``(M, 3)`` relative poses, step k = pose k+1 in frame k.

    Returns:
        ``(M + 1, 3)`` poses, theta wrapped.
    """
    headings = start_xyt[2] + np.concatenate([[0.0], np.cumsum(steps_xyt[:, 2])])
    c, s = np.cos(headings[:-1]), np.sin(headings[:-1])
    dx = c * steps_xyt[:, 0] - s * steps_xyt[:, 1]
    dy = s * steps_xyt[:, 0] + c * steps_xyt[:, 1]
    poses = np.empty((steps_xyt.shape[0] + 1, 3))
    poses[:, 0] = start_xyt[0] + np.concatenate([[0.0], np.cumsum(dx)])
    poses[:, 1] = start_xyt[1] + np.concatenate([[0.0], np.cumsum(dy)])
    poses[:, 2] = se2.wrap_angle(headings)
    return poses


# ----------------------------------------------------------------- writing
def _upper(info: FloatArray) -> FloatArray:
    """``(K, 6)`` g2o-ordered upper triangles of ``(K, 3, 3)`` matrices."""
    return np.stack([info[:, r, c] for r, c in _G2O_INFO_ORDER], axis=1)


def _rows(tag: str, ids: IntArray, values: FloatArray) -> list[str]:
    """Lines ``tag id... value...`` with shortest round-trip float text (repr)."""
    return [
        " ".join([tag, *map(str, row_ids), *map(repr, row_values)])
        for row_ids, row_values in zip(ids.tolist(), values.tolist(), strict=True)
    ]


def write_g2o(path: str | Path, graph: PoseGraph, ids: IntArray | None = None) -> None:
    """Write a graph as g2o: ``VERTEX_SE2``, ``FIX``, ``EDGE_SE2``, ``EDGE_SE2_PRIOR``.

    Floats are written with ``repr`` (shortest text that parses back to the
    same double), so :func:`read_graph` returns exactly the same values.

    Args:
        path: output file.
        graph: the graph; current pose values are written as vertices.
        ids: ``(N,)`` vertex ids for the poses; ``0..N-1`` when omitted.
    """
    n = graph.num_poses
    vertex_ids = np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
    if vertex_ids.shape != (n,):
        raise ValueError(f"ids has shape {vertex_ids.shape}, expected ({n},)")
    prior = graph.factor_kind == FactorKind.PRIOR
    edge_ids = np.column_stack([vertex_ids[graph.factor_i], vertex_ids[graph.factor_j]])
    values = np.concatenate([graph.factor_z_xyt, _upper(graph.factor_info)], axis=1)
    lines = _rows("VERTEX_SE2", vertex_ids[:, None], graph.poses_xyt)
    lines += [f"FIX {v}" for v in vertex_ids[graph.fixed].tolist()]
    # Factors keep their order; a prior names its one vertex.
    factor_lines = np.empty(graph.num_factors, dtype=object)
    factor_lines[~prior] = _rows("EDGE_SE2", edge_ids[~prior], values[~prior])
    factor_lines[prior] = _rows(_PRIOR_TAG, edge_ids[prior, :1], values[prior])
    lines += factor_lines.tolist()
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
