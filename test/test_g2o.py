"""Tests of the g2o / TORO reader and writer."""

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posegraph_ros.core import se2
from posegraph_ros.core.g2o import G2OFormatError, odometry_chain, read_graph, write_g2o
from posegraph_ros.core.graph import FactorKind

DATA = Path(__file__).parent / "data"

# (poses, edges, sequential edges, loop closures, has VERTEX lines) from the datasets README.
README_COUNTS = {
    "intel": (1728, 2512, 1727, 785, True),
    "mit": (808, 827, 807, 20, True),
    "m3500": (3500, 5453, 3499, 1954, True),
    "csail": (1045, 1172, 1044, 128, False),
}


def _chi2(graph) -> float:
    rel = graph.relative_mask()
    i, j = graph.factor_i[rel], graph.factor_j[rel]
    poses = graph.poses_xyt
    e = se2.edge_error(poses[i], poses[j], graph.factor_z_xyt[rel])
    return float(np.einsum("ka,kab,kb->", e, graph.factor_info[rel], e))


@pytest.mark.parametrize("name", sorted(README_COUNTS))
def test_datasets_parse_with_readme_counts(name):
    n_poses, n_edges, n_seq, n_loops, has_vertices = README_COUNTS[name]
    data = read_graph(DATA / "graphs" / f"{name}.g2o")
    g = data.graph
    assert g.num_poses == n_poses
    assert g.num_factors == n_edges
    assert int((g.factor_kind == FactorKind.ODOMETRY).sum()) == n_seq
    assert int((g.factor_kind == FactorKind.LOOP).sum()) == n_loops
    assert data.has_vertices is has_vertices
    assert data.fmt == "g2o"
    np.testing.assert_array_equal(data.ids, np.arange(n_poses))
    info = g.factor_info
    np.testing.assert_array_equal(info, np.transpose(info, (0, 2, 1)))
    assert np.linalg.eigvalsh(info)[:, 0].min() > 0


def test_round_trip_is_exact(tmp_path):
    first = read_graph(DATA / "graphs" / "intel.g2o").graph
    out = tmp_path / "intel_rt.g2o"
    write_g2o(out, first)
    second = read_graph(out).graph
    np.testing.assert_array_equal(second.poses_xyt, first.poses_xyt)
    np.testing.assert_array_equal(second.factor_i, first.factor_i)
    np.testing.assert_array_equal(second.factor_j, first.factor_j)
    np.testing.assert_array_equal(second.factor_z_xyt, first.factor_z_xyt)
    np.testing.assert_array_equal(second.factor_info, first.factor_info)
    np.testing.assert_array_equal(second.factor_kind, first.factor_kind)


def test_csail_without_vertices_is_initialized_by_chaining_odometry():
    data = read_graph(DATA / "graphs" / "csail.g2o")
    g = data.graph
    np.testing.assert_array_equal(g.poses_xyt[0], [0.0, 0.0, 0.0])
    odo = np.flatnonzero(g.factor_kind == FactorKind.ODOMETRY)
    # Chaining satisfies every odometry edge exactly (up to rounding).
    e = se2.edge_error(
        g.poses_xyt[g.factor_i[odo]], g.poses_xyt[g.factor_j[odo]], g.factor_z_xyt[odo]
    )
    assert np.abs(e).max() < 1e-9


def test_wrong_field_count_names_file_and_line(tmp_path):
    bad = tmp_path / "x.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n# c\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0\n")
    with pytest.raises(
        G2OFormatError, match=r"x\.g2o:4: EDGE_SE2 expects 11 fields after the tag, got 10"
    ):
        read_graph(bad)


MALFORMED = DATA / "malformed"

# fixture -> (1-based line the error must name, regex of the message)
MALFORMED_CASES = {
    "wrong_field_count.g2o": (6, r"EDGE_SE2 expects 11 fields after the tag, got 10"),
    "not_a_number.g2o": (5, r"'zero' is not a number"),
    "nan_value.g2o": (5, r"NaN or infinite"),
    "inf_vertex.g2o": (4, r"NaN or infinite"),
    "unknown_vertex.g2o": (5, r"unknown vertex id 7"),
    "duplicate_vertex.g2o": (4, r"duplicate vertex id 1"),
    "non_pd_information.g2o": (5, r"not positive definite"),
    "non_integer_id.g2o": (4, r"'1\.5' is not an integer"),
    "fix_unknown_vertex.g2o": (6, r"FIX refers to unknown vertex id 9"),
    "mixed_formats.g2o": (5, r"mixes TORO"),
    "toro_wrong_field_count.graph": (3, r"EDGE2 expects 11 fields after the tag, got 10"),
    "prior_wrong_field_count.g2o": (5, r"EDGE_SE2_PRIOR expects 10 fields after the tag, got 9"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED_CASES))
def test_malformed_file_raises_with_file_and_line(name):
    line, message = MALFORMED_CASES[name]
    with pytest.raises(G2OFormatError, match=f"^{re.escape(name)}:{line}: .*{message}"):
        read_graph(MALFORMED / name)


@pytest.mark.parametrize("name", ["empty.g2o", "no_vertices_broken_chain.g2o"])
def test_unusable_file_raises_naming_the_file(name):
    with pytest.raises(G2OFormatError, match=f"^{re.escape(name)}: "):
        read_graph(MALFORMED / name)


def _num(values):
    """Shortest round-trip text of floats, space separated."""
    return " ".join(repr(float(v)) for v in values)


def _random_graph_file(tmp_path, rng):
    """A small g2o file with shuffled sparse ids, reversed edges, a prior and FIX lines."""
    ids = np.array([10, 3, 42, 7, 99])
    poses = rng.uniform(-5, 5, (5, 3))
    poses[:, 2] = rng.uniform(-np.pi, np.pi, 5)
    lines = [f"VERTEX_SE2 {v} {_num(p)}" for v, p in zip(ids, poses, strict=True)]
    lines.append("FIX 3 42")
    pairs = [(10, 3), (3, 42), (7, 42), (7, 99), (99, 10)]
    for a, b in pairs:
        z = rng.normal(size=3)
        lines.append(f"EDGE_SE2 {a} {b} {_num(z)} 5.5 0.25 0.125 6.5 -0.5 9.75")
    lines.append("EDGE_SE2_PRIOR 10 0.5 -0.25 0.1 100 0 0 100 0 400")
    path = tmp_path / "small.g2o"
    path.write_text("\n".join(lines) + "\n")
    return path, ids, poses, pairs


def test_sparse_ids_fix_prior_and_reversed_edges(tmp_path):
    path, ids, poses, pairs = _random_graph_file(tmp_path, np.random.default_rng(1))
    data = read_graph(path)
    g = data.graph
    np.testing.assert_array_equal(data.ids, ids)
    np.testing.assert_array_equal(g.poses_xyt, poses)
    np.testing.assert_array_equal(g.fixed, [False, True, True, False, False])
    index = {int(v): k for k, v in enumerate(ids)}
    rel = g.relative_mask()
    np.testing.assert_array_equal(g.factor_i[rel], [index[a] for a, _ in pairs])
    np.testing.assert_array_equal(g.factor_j[rel], [index[b] for _, b in pairs])
    expected_info = np.array([[5.5, 0.25, 0.125], [0.25, 6.5, -0.5], [0.125, -0.5, 9.75]])
    np.testing.assert_array_equal(g.factor_info[0], expected_info)
    prior = np.flatnonzero(~rel)
    assert prior.tolist() == [5]
    assert g.factor_i[5] == g.factor_j[5] == index[10]
    assert g.factor_kind[5] == FactorKind.PRIOR
    np.testing.assert_array_equal(g.factor_z_xyt[5], [0.5, -0.25, 0.1])
    np.testing.assert_array_equal(g.factor_info[5], np.diag([100.0, 100.0, 400.0]))


def test_round_trip_keeps_ids_fix_and_priors_exactly(tmp_path):
    path, *_ = _random_graph_file(tmp_path, np.random.default_rng(2))
    first = read_graph(path)
    out = tmp_path / "again.g2o"
    write_g2o(out, first.graph, first.ids)
    second = read_graph(out)
    np.testing.assert_array_equal(second.ids, first.ids)
    np.testing.assert_array_equal(second.graph.fixed, first.graph.fixed)
    for name in ("poses_xyt", "factor_i", "factor_j", "factor_z_xyt", "factor_info", "factor_kind"):
        np.testing.assert_array_equal(getattr(second.graph, name), getattr(first.graph, name))
    assert "EDGE_SE2_PRIOR 10 " in out.read_text()


def test_edges_stored_backwards_are_kept_as_given():
    g = read_graph(DATA / "graphs" / "mit.g2o").graph
    backwards = g.factor_i > g.factor_j
    assert int(backwards.sum()) == 20
    assert not np.any(g.factor_kind[backwards] == FactorKind.ODOMETRY)


def _manual_chain(g):
    """Sequential reference: compose the first k-1 <-> k edge for every k, one at a time."""
    poses = [g.poses_xyt[0].copy()]
    for k in range(1, g.num_poses):
        for f in range(g.num_factors):
            a, b = int(g.factor_i[f]), int(g.factor_j[f])
            if (a, b) == (k - 1, k):
                step = g.factor_z_xyt[f]
                break
            if (a, b) == (k, k - 1):
                step = se2.inverse(g.factor_z_xyt[f])
                break
        poses.append(se2.t2v(se2.v2t(poses[-1]) @ se2.v2t(step)))
    return np.array(poses)


def test_toro_w100_parses_and_chains_backward_odometry(caplog):
    with caplog.at_level("WARNING"):
        data = read_graph(DATA / "w100.graph")
    g = data.graph
    assert data.fmt == "toro"
    assert (g.num_poses, g.num_factors) == (100, 300)
    assert "EQUIV" in caplog.text
    # First edge of the file: "EDGE2 1 0 -0.99879 0.0417574 -0.00818381", unit information.
    assert (g.factor_i[0], g.factor_j[0]) == (1, 0)
    np.testing.assert_array_equal(g.factor_z_xyt[0], [-0.99879, 0.0417574, -0.00818381])
    np.testing.assert_allclose(g.factor_info[0], np.eye(3), atol=1e-15)
    chain = odometry_chain(g)
    manual = _manual_chain(g)
    np.testing.assert_allclose(chain[:, :2], manual[:, :2], atol=1e-9)
    np.testing.assert_allclose(se2.wrap_angle(chain[:, 2] - manual[:, 2]), 0.0, atol=1e-9)


def _toro_upper(path):
    rows = [line.split() for line in open(path) if line.startswith("EDGE2")]
    return np.array([r[3:6] for r in rows], float), np.array([r[6:] for r in rows], float)


def test_toro_matches_g2o_copy_and_information_is_rotated_into_g2o_frame():
    toro = read_graph(DATA / "m3500_p_toro_first200.graph")
    g2o = read_graph(DATA / "m3500_first200.g2o")
    assert toro.fmt == "toro"
    np.testing.assert_array_equal(toro.ids, g2o.ids)
    np.testing.assert_array_equal(toro.graph.factor_i, g2o.graph.factor_i)
    np.testing.assert_array_equal(toro.graph.factor_j, g2o.graph.factor_j)
    np.testing.assert_array_equal(toro.graph.factor_z_xyt, g2o.graph.factor_z_xyt)
    np.testing.assert_allclose(toro.graph.poses_xyt, g2o.graph.poses_xyt, atol=2e-3)
    z, upper = _toro_upper(DATA / "m3500_p_toro_first200.graph")
    for k in range(0, len(z), 17):
        i11, i12, i22, i33, i13, i23 = upper[k]
        omega_toro = np.array([[i11, i12, i13], [i12, i22, i23], [i13, i23, i33]])
        c, s = np.cos(z[k, 2]), np.sin(z[k, 2])
        t = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(toro.graph.factor_info[k], t.T @ omega_toro @ t, rtol=1e-12)
    raw = read_graph(DATA / "m3500_p_toro_first200.graph", rotate_toro_information=False)
    np.testing.assert_array_equal(raw.graph.factor_info[:, 0, 1], upper[:, 1])
    np.testing.assert_array_equal(raw.graph.factor_info[:, 1, 1], upper[:, 2])
    np.testing.assert_array_equal(raw.graph.factor_info[:, 2, 2], upper[:, 3])


def test_toro_chi2_with_frame_i_residual_equals_g2o_chi2():
    data = read_graph(DATA / "m3500_p_toro_first200.graph")
    g = data.graph
    rng = np.random.default_rng(3)
    poses = g.poses_xyt + rng.normal(scale=0.05, size=g.poses_xyt.shape)
    xi, xj, z = poses[g.factor_i], poses[g.factor_j], g.factor_z_xyt
    e = se2.edge_error(xi, xj, z)
    _, upper = _toro_upper(DATA / "m3500_p_toro_first200.graph")
    omega = np.zeros((len(z), 3, 3))
    for col, (r, c) in enumerate([(0, 0), (0, 1), (1, 1), (2, 2), (0, 2), (1, 2)]):
        omega[:, r, c] = omega[:, c, r] = upper[:, col]
    # TORO's residual: translation error in the frame of pose i.
    rel = se2.between(xi, xj)
    e_frame_i = np.column_stack([rel[:, 0] - z[:, 0], rel[:, 1] - z[:, 1], e[:, 2]])
    chi2_toro = np.einsum("ka,kab,kb->", e_frame_i, omega, e_frame_i)
    chi2_g2o = np.einsum("ka,kab,kb->", e, g.factor_info, e)
    np.testing.assert_allclose(chi2_g2o, chi2_toro, rtol=1e-10)


def test_fix_lines_mark_poses_fixed(tmp_path):
    path = tmp_path / "fix.g2o"
    text = (MALFORMED / "wrong_field_count.g2o").read_text().splitlines()[:3]
    text += ["EDGE_SE2 0 1 1 0 0 10 0 0 10 0 20", "EDGE_SE2 1 2 1 0 0 10 0 0 10 0 20", "FIX 0 2"]
    path.write_text("\n".join(text) + "\n")
    np.testing.assert_array_equal(read_graph(path).graph.fixed, [True, False, True])


def test_unknown_tags_are_skipped_with_a_warning(tmp_path, caplog):
    path = tmp_path / "landmarks.g2o"
    path.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_XY 5 1 2\nVERTEX_SE2 1 1 0 0\n"
        "EDGE_SE2_XY 0 5 1 2 1 0 1\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"
    )
    with caplog.at_level("WARNING"):
        data = read_graph(path)
    assert (data.graph.num_poses, data.graph.num_factors) == (2, 1)
    assert "VERTEX_XY" in caplog.text and "EDGE_SE2_XY" in caplog.text


_TOKENS = st.sampled_from(
    [
        "VERTEX_SE2",
        "EDGE_SE2",
        "VERTEX2",
        "EDGE2",
        "EDGE_SE2_PRIOR",
        "FIX",
        "EQUIV",
        "#",
        "0",
        "1",
        "2",
        "-1",
        "0.5",
        "1e308",
        "-1e308",
        "nan",
        "inf",
        "x",
        "1.5",
        "99999999999999999999",
        "10",
        "0",
        "0",
        "1",
        "1",
    ]
)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.lists(_TOKENS, min_size=0, max_size=13), min_size=0, max_size=8))
def test_random_input_raises_only_g2o_format_error(tmp_path, lines):
    path = tmp_path / "fuzz.g2o"
    path.write_text("\n".join(" ".join(tokens) for tokens in lines) + "\n")
    try:
        data = read_graph(path)
    except G2OFormatError:
        return
    assert np.isfinite(data.graph.factor_info).all()
    assert data.graph.num_poses == data.ids.shape[0]


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_g2o_format_error(tmp_path, blob):
    path = tmp_path / "fuzz.g2o"
    path.write_bytes(b"VERTEX_SE2 0 0 0 0\n" + blob)
    try:
        read_graph(path)
    except G2OFormatError:
        pass
