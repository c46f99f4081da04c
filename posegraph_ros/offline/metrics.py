"""Trajectory metrics: ATE/APE, RPE, timestamp association, Kümmerle relations error.

Conventions follow evo 1.38.1 (``evo_ape``/``evo_rpe``) so the numbers can be compared:

* Statistics of an error vector: ``rmse, mean, median, std (population), min, max, sse``.
* APE error of pose k: translation ``|p_est - p_ref|`` (m) by default, or the angle of
  ``R_est^T R_ref``; the estimate is aligned to the reference first (Umeyama, SE(3), Sim(3)
  or planar SE(2)), optionally then projected onto the xy plane.
* RPE of a pair (i, j): ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the reference and P the
  estimate; translation ``|t(E)|`` (m) or rotation angle of E. Pairs are "consecutive pairs"
  selected on the *estimate*, as evo does by default (``pairs_from="reference"`` selects on
  the reference): by frames, indices ``0, d, 2d, ...``; by metres (evo 1.38.1), index 0, then
  each next index whose path travelled since the previous selected one reaches ``delta`` (the
  running path restarts at zero on every selected index). Older evo releases did not select
  index 0 (``legacy_path_pairs=True`` reproduces their published numbers).
* Association by stamps: for each stamp of the shorter trajectory, the nearest stamp of the
  longer one, kept if the difference is at most ``max_diff_ns`` (evo's ``--t_max_diff``,
  0.01 s by default).

Poses in 3-D are given as positions ``(N, 3)`` plus rotation matrices ``(N, 3, 3)``; the
planar helpers (``ate_se2``, ``rpe_se2``, ``relations_error``) take ``(N, 3)`` poses
``[x, y, theta]`` and return flat dicts of floats for JSON reports. Stamps are int64 ns.
No rclpy here.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posegraph_ros.core import se2

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

Alignment = Literal["none", "se2", "sim2", "se3", "sim3"]
PoseRelation = Literal["trans_m", "angle_rad", "angle_deg"]
DeltaUnit = Literal["frames", "m"]
PairSource = Literal["estimate", "reference"]
Lookup = Literal["interpolate", "nearest"]

STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max", "sse")
# evo's default --t_max_diff of 0.01 s.
DEFAULT_MAX_DIFF_NS = 10_000_000

_log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- statistics
def error_stats(errors: ArrayLike) -> dict[str, float]:
    """Summary statistics of an error vector, as evo reports them.

    Args:
        errors: ``(N,)`` non-negative errors (any unit).

    Returns:
        ``rmse, mean, median, std, min, max, sse`` (std with ddof = 0); all NaN when empty.
    """
    err = np.asarray(errors, dtype=np.float64).reshape(-1)
    if err.size == 0:
        return dict.fromkeys(STAT_KEYS, float("nan"))
    squared = err * err
    return {
        "rmse": float(np.sqrt(np.mean(squared))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "std": float(np.std(err)),
        "min": float(np.min(err)),
        "max": float(np.max(err)),
        "sse": float(np.sum(squared)),
    }


def rotation_angles(rotations: ArrayLike) -> FloatArray:
    """Angle of each rotation matrix (the norm of its rotation vector).

    Args:
        rotations: ``(N, 3, 3)`` rotation matrices.

    Returns:
        ``(N,)`` angles in radians, in [0, pi].
    """
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    # atan2 of sin and cos stays accurate near 0, where arccos of the trace loses digits.
    vee = np.stack(
        [rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]],
        axis=-1,
    )
    sin_angle = 0.5 * np.linalg.norm(vee, axis=-1)
    cos_angle = 0.5 * (np.trace(rot, axis1=1, axis2=2) - 1.0)
    return np.arctan2(sin_angle, cos_angle)


# --------------------------------------------------------------------------- alignment
def umeyama_alignment(
    src_xyz: ArrayLike, dst_xyz: ArrayLike, with_scale: bool = False
) -> tuple[FloatArray, FloatArray, float]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991).

    Args:
        src_xyz: ``(N, d)`` points to move (d = 2 or 3).
        dst_xyz: ``(N, d)`` corresponding target points.
        with_scale: estimate the scale s too (Sim(d)); otherwise s = 1 (SE(d)).

    Returns:
        ``(R (d, d), t (d,), s)``; R is a proper rotation (det +1).

    Raises:
        ValueError: on mismatched shapes, fewer than 2 points, or (with scale) coincident
            source points.
    """
    src = np.asarray(src_xyz, dtype=np.float64)
    dst = np.asarray(dst_xyz, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2:
        raise ValueError(f"point sets must be (N, d) of one shape, got {src.shape}, {dst.shape}")
    if src.shape[0] < 2:
        raise ValueError(f"need at least 2 point pairs to align, got {src.shape[0]}")
    mean_src, mean_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    cov = dst_c.T @ src_c / src.shape[0]
    u, singular, vt = np.linalg.svd(cov)
    # Flip the weakest axis when the best orthogonal fit is a reflection.
    signs = np.ones(src.shape[1])
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        signs[-1] = -1.0
    rot = (u * signs) @ vt
    scale = 1.0
    if with_scale:
        var_src = float(np.sum(src_c * src_c)) / src.shape[0]
        if var_src <= 0.0:
            raise ValueError("cannot estimate a scale from coincident source points")
        scale = float(np.sum(singular * signs)) / var_src
    trans = mean_dst - scale * rot @ mean_src
    return rot, trans, scale


def yaw_rotation(yaw: float) -> FloatArray:
    """``(3, 3)`` rotation about z by ``yaw`` radians."""
    rot = np.eye(3)
    rot[:2, :2] = se2.rot2(np.array([yaw]))[0]
    return rot


def align_poses(
    src_xyz: ArrayLike, src_rot: ArrayLike, dst_xyz: ArrayLike, align: Alignment
) -> tuple[FloatArray, FloatArray]:
    """Move a trajectory onto another by the Umeyama fit of their positions.

    ``"se2"``/``"sim2"`` fit x, y only and rotate about z (planar trajectories);
    ``"se3"``/``"sim3"`` fit all three axes. The fitted transform is applied to whole poses
    (positions scaled, rotated, translated; orientations rotated).

    Args:
        src_xyz: ``(N, 3)`` positions to move.
        src_rot: ``(N, 3, 3)`` their orientations.
        dst_xyz: ``(N, 3)`` corresponding target positions.
        align: ``"none"``, ``"se2"``, ``"sim2"``, ``"se3"`` or ``"sim3"``.

    Returns:
        ``(positions (N, 3), rotations (N, 3, 3))`` of the moved trajectory.
    """
    xyz = np.asarray(src_xyz, dtype=np.float64)
    rots = np.asarray(src_rot, dtype=np.float64)
    dst = np.asarray(dst_xyz, dtype=np.float64)
    if align == "none":
        return xyz.copy(), rots.copy()
    if align in ("se2", "sim2"):
        rot2d, trans2d, scale = umeyama_alignment(xyz[:, :2], dst[:, :2], align == "sim2")
        rot = yaw_rotation(float(np.arctan2(rot2d[1, 0], rot2d[0, 0])))
        trans = np.array([trans2d[0], trans2d[1], 0.0])
    elif align in ("se3", "sim3"):
        rot, trans, scale = umeyama_alignment(xyz, dst, align == "sim3")
    else:
        raise ValueError(f"unknown alignment {align!r}")
    return scale * xyz @ rot.T + trans, rot @ rots


def project_to_xy(xyz: ArrayLike, rotations: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Project poses onto the xy plane: z = 0, orientation reduced to its heading.

    Args:
        xyz: ``(N, 3)`` positions.
        rotations: ``(N, 3, 3)`` orientations.

    Returns:
        ``(positions (N, 3), rotations (N, 3, 3))`` in the plane.
    """
    pos = np.array(xyz, dtype=np.float64)
    pos[:, 2] = 0.0
    rot = np.asarray(rotations, dtype=np.float64)
    yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    planar = np.zeros_like(rot)
    planar[:, :2, :2] = se2.rot2(yaw)
    planar[:, 2, 2] = 1.0
    return pos, planar


# --------------------------------------------------------------------------- association
def associate_stamps(
    stamps_a_ns: ArrayLike, stamps_b_ns: ArrayLike, max_diff_ns: int = DEFAULT_MAX_DIFF_NS
) -> tuple[IntArray, IntArray]:
    """Match two stamp sequences as evo's ``associate_trajectories`` does.

    Each stamp of the shorter sequence (``b`` when the lengths are equal) takes the nearest
    stamp of the longer one, kept when ``|dt| <= max_diff_ns``. A stamp of the longer sequence
    can be matched more than once, as in evo. The differences are compared in float64
    seconds, as evo compares them, so a stamp exactly midway between two (common with
    round-number rates) and a difference of exactly ``max_diff_ns`` fall the way they fall
    in evo.

    Args:
        stamps_a_ns: ``(N,)`` int64 stamps.
        stamps_b_ns: ``(M,)`` int64 stamps.
        max_diff_ns: largest accepted stamp difference, ns.

    Returns:
        ``(idx_a, idx_b)``: matching indices into a and b, in the order of the shorter one.
    """
    a = np.asarray(stamps_a_ns, dtype=np.int64).reshape(-1)
    b = np.asarray(stamps_b_ns, dtype=np.int64).reshape(-1)
    if a.size == 0 or b.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy()
    if b.size > a.size:
        idx_a, idx_b = _nearest_matches(a, b, max_diff_ns)
    else:
        idx_b, idx_a = _nearest_matches(b, a, max_diff_ns)
    return idx_a, idx_b


def ns_to_float_seconds(stamps_ns: ArrayLike) -> FloatArray:
    """Stamps as float64 seconds, rounded like parsing their decimal text.

    Whole seconds convert exactly and the fraction is rounded once, so the result equals
    ``float("<s>.<ns>")`` up to one unit in the last place even for epoch stamps.

    Args:
        stamps_ns: int64 stamps, any shape.

    Returns:
        Seconds, same shape.
    """
    whole, frac = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    return whole.astype(np.float64) + frac.astype(np.float64) / 1e9


def _nearest_matches(
    query_ns: IntArray, pool_ns: IntArray, max_diff_ns: int
) -> tuple[IntArray, IntArray]:
    """Indices of queries with a pool stamp within tolerance, and of that nearest stamp."""
    order = np.argsort(pool_ns, kind="stable")
    pool_sorted = pool_ns[order]
    right = np.clip(np.searchsorted(pool_sorted, query_ns, side="left"), 0, pool_sorted.size - 1)
    left = np.clip(right - 1, 0, None)
    query_s = ns_to_float_seconds(query_ns)
    diff_left = np.abs(ns_to_float_seconds(pool_sorted[left]) - query_s)
    diff_right = np.abs(ns_to_float_seconds(pool_sorted[right]) - query_s)
    # evo's argmin takes the first minimum: the earlier stamp on a tie.
    take_left = diff_left <= diff_right
    nearest = np.where(take_left, left, right)
    diff = np.where(take_left, diff_left, diff_right)
    # Among equal pool stamps the first in input order: the first of the run in the stable sort.
    first_of_run = np.searchsorted(pool_sorted, pool_sorted[nearest], side="left")
    ok = diff <= max_diff_ns / 1e9
    return np.flatnonzero(ok).astype(np.int64), order[first_of_run[ok]].astype(np.int64)


# --------------------------------------------------------------------------- APE
def ape_errors(
    ref_xyz: ArrayLike,
    ref_rot: ArrayLike,
    est_xyz: ArrayLike,
    est_rot: ArrayLike,
    relation: PoseRelation = "trans_m",
) -> FloatArray:
    """Per-pose absolute error of already associated and aligned trajectories.

    Args:
        ref_xyz: ``(N, 3)`` reference positions.
        ref_rot: ``(N, 3, 3)`` reference orientations.
        est_xyz: ``(N, 3)`` estimated positions.
        est_rot: ``(N, 3, 3)`` estimated orientations.
        relation: ``"trans_m"`` (m), ``"angle_rad"`` or ``"angle_deg"``.

    Returns:
        ``(N,)`` errors.
    """
    if relation == "trans_m":
        return np.linalg.norm(np.asarray(est_xyz) - np.asarray(ref_xyz), axis=1)
    delta_rot = np.swapaxes(np.asarray(est_rot), 1, 2) @ np.asarray(ref_rot)
    return _angle_in(rotation_angles(delta_rot), relation)


def _angle_in(angles_rad: FloatArray, relation: PoseRelation) -> FloatArray:
    if relation == "angle_deg":
        return np.rad2deg(angles_rad)
    if relation == "angle_rad":
        return angles_rad
    raise ValueError(f"unknown pose relation {relation!r}")


def ape(
    ref_xyz: ArrayLike,
    ref_rot: ArrayLike,
    est_xyz: ArrayLike,
    est_rot: ArrayLike,
    align: Alignment = "se3",
    relation: PoseRelation = "trans_m",
    project_xy: bool = False,
) -> dict[str, float]:
    """Absolute pose error statistics of associated trajectories (``evo_ape``).

    Args:
        ref_xyz: ``(N, 3)`` reference positions.
        ref_rot: ``(N, 3, 3)`` reference orientations.
        est_xyz: ``(N, 3)`` estimated positions (row k matches reference row k).
        est_rot: ``(N, 3, 3)`` estimated orientations.
        align: alignment of the estimate to the reference (``-a`` is ``"se3"``,
            ``-as`` is ``"sim3"``).
        relation: ``"trans_m"`` (evo default), ``"angle_rad"`` or ``"angle_deg"``.
        project_xy: project both onto the xy plane after alignment
            (``--project_to_plane xy``).

    Returns:
        ``rmse, mean, median, std, min, max, sse`` and ``n`` (pose count).
    """
    est_xyz, est_rot = align_poses(est_xyz, est_rot, ref_xyz, align)
    if project_xy:
        ref_xyz, ref_rot = project_to_xy(ref_xyz, ref_rot)
        est_xyz, est_rot = project_to_xy(est_xyz, est_rot)
    errors = ape_errors(ref_xyz, ref_rot, est_xyz, est_rot, relation)
    return {**error_stats(errors), "n": float(errors.size)}


# --------------------------------------------------------------------------- RPE
def rpe_pair_indices(
    positions_xyz: ArrayLike,
    delta: float,
    unit: DeltaUnit = "frames",
    legacy_path_pairs: bool = False,
) -> tuple[IntArray, IntArray]:
    """Consecutive pose pairs ``delta`` frames or ``delta`` metres of path apart (evo rule).

    By metres (evo 1.38.1): pose 0 is selected, then each pose whose path travelled since the
    previously selected one reaches ``delta``; pairs join consecutive selected poses.

    Args:
        positions_xyz: ``(N, d)`` positions the path length is measured on.
        delta: positive step, frames (integer) or metres.
        unit: ``"frames"`` or ``"m"``.
        legacy_path_pairs: by metres, the rule of evo before 1.38.1 (its published result
            files): pose 0 is not selected, so the first pair starts ``delta`` into the path.

    Returns:
        ``(i, j)`` index arrays of the pairs.
    """
    pos = np.asarray(positions_xyz, dtype=np.float64)
    n = pos.shape[0]
    if delta <= 0:
        raise ValueError(f"delta must be positive, got {delta}")
    if unit == "frames":
        if int(delta) != delta:
            raise ValueError(f"delta in frames must be an integer, got {delta}")
        ids = np.arange(0, n, int(delta), dtype=np.int64)
    elif unit == "m":
        ids = _path_step_ids(pos, float(delta))
        if not legacy_path_pairs:
            ids = np.concatenate([np.zeros(1, dtype=np.int64), ids])
    else:
        raise ValueError(f"unknown delta unit {unit!r}")
    return ids[:-1], ids[1:]


def _path_step_ids(pos: FloatArray, delta_m: float) -> IntArray:
    """Indices where the path travelled since the previous selected index reaches delta."""
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1) if len(pos) > 1 else np.zeros(0)
    path_m = np.cumsum(steps)
    ids: list[int] = []
    # The first selected index is measured from pose 0, which itself is not selected.
    start = 0
    while start < steps.size:
        offset = path_m[start - 1] if start > 0 else 0.0
        guess = start + int(np.searchsorted(path_m[start:], offset + delta_m, side="left"))
        # Re-sum the segment from zero, as evo's running sum restarts on each selected index,
        # so a step landing within rounding of delta is decided the same way.
        segment = np.cumsum(steps[start : min(guess + 2, steps.size)])
        k = int(np.searchsorted(segment, delta_m, side="left"))
        if k >= segment.size:
            segment = np.cumsum(steps[start:])
            k = int(np.searchsorted(segment, delta_m, side="left"))
        if k >= segment.size:
            break
        start += k + 1
        ids.append(start)
    return np.asarray(ids, dtype=np.int64)


def rpe_errors(
    ref_xyz: ArrayLike,
    ref_rot: ArrayLike,
    est_xyz: ArrayLike,
    est_rot: ArrayLike,
    pair_i: ArrayLike,
    pair_j: ArrayLike,
    relation: PoseRelation = "trans_m",
) -> FloatArray:
    """Relative pose error ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` of each pair.

    Args:
        ref_xyz: ``(N, 3)`` reference positions Q.
        ref_rot: ``(N, 3, 3)`` reference orientations.
        est_xyz: ``(N, 3)`` estimated positions P.
        est_rot: ``(N, 3, 3)`` estimated orientations.
        pair_i: ``(K,)`` first indices.
        pair_j: ``(K,)`` second indices.
        relation: ``"trans_m"``, ``"angle_rad"`` or ``"angle_deg"``.

    Returns:
        ``(K,)`` errors.
    """
    q_t, q_r = _relative(np.asarray(ref_xyz), np.asarray(ref_rot), pair_i, pair_j)
    p_t, p_r = _relative(np.asarray(est_xyz), np.asarray(est_rot), pair_i, pair_j)
    q_rt = np.swapaxes(q_r, 1, 2)
    if relation == "trans_m":
        return np.linalg.norm(np.einsum("kab,kb->ka", q_rt, p_t - q_t), axis=1)
    return _angle_in(rotation_angles(q_rt @ p_r), relation)


def _relative(
    xyz: FloatArray, rot: FloatArray, i: ArrayLike, j: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Translation ``(K, 3)`` and rotation ``(K, 3, 3)`` of ``T_i^-1 T_j``."""
    rot_it = np.swapaxes(rot[i], 1, 2)
    return np.einsum("kab,kb->ka", rot_it, xyz[j] - xyz[i]), rot_it @ rot[j]


def rpe(
    ref_xyz: ArrayLike,
    ref_rot: ArrayLike,
    est_xyz: ArrayLike,
    est_rot: ArrayLike,
    delta: float = 1,
    unit: DeltaUnit = "frames",
    relation: PoseRelation = "trans_m",
    pairs_from: PairSource = "estimate",
    legacy_path_pairs: bool = False,
) -> dict[str, float]:
    """Relative pose error statistics of associated trajectories (``evo_rpe``, unaligned).

    Args:
        ref_xyz: ``(N, 3)`` reference positions.
        ref_rot: ``(N, 3, 3)`` reference orientations.
        est_xyz: ``(N, 3)`` estimated positions.
        est_rot: ``(N, 3, 3)`` estimated orientations.
        delta: step between pair members (``-d``), frames or metres.
        unit: ``"frames"`` (``-u f``) or ``"m"`` (``-u m``).
        relation: ``"trans_m"`` (evo default), ``"angle_rad"`` or ``"angle_deg"``.
        pairs_from: trajectory whose path selects the pairs; evo uses the estimate.
        legacy_path_pairs: the by-metres pair rule of evo before 1.38.1.

    Returns:
        ``rmse, mean, median, std, min, max, sse`` and ``n`` (pair count).
    """
    path_xyz = est_xyz if pairs_from == "estimate" else ref_xyz
    pair_i, pair_j = rpe_pair_indices(path_xyz, delta, unit, legacy_path_pairs)
    errors = rpe_errors(ref_xyz, ref_rot, est_xyz, est_rot, pair_i, pair_j, relation)
    return {**error_stats(errors), "n": float(errors.size)}


# --------------------------------------------------------------------------- planar helpers
def planar_to_3d(poses_xyt: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Planar poses as 3-D positions (z = 0) and rotations about z.

    Args:
        poses_xyt: ``(N, 3)`` poses ``[x, y, theta]``.

    Returns:
        ``(positions (N, 3), rotations (N, 3, 3))``.
    """
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    xyz = np.column_stack([poses[:, :2], np.zeros(len(poses))])
    rot = np.zeros((len(poses), 3, 3))
    rot[:, :2, :2] = se2.rot2(poses[:, 2])
    rot[:, 2, 2] = 1.0
    return xyz, rot


def _prefixed(stats: dict[str, float], prefix: str) -> dict[str, float]:
    return {f"{prefix}{key}": value for key, value in stats.items()}


def _associated_planar(
    stamps_est_ns: ArrayLike,
    est_xyt: ArrayLike,
    stamps_gt_ns: ArrayLike,
    gt_xyt: ArrayLike,
    max_diff_ns: int,
) -> tuple[FloatArray, FloatArray]:
    """Estimate and ground-truth rows matched by stamp: ``(est (K, 3), gt (K, 3))``."""
    est = np.asarray(est_xyt, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_xyt, dtype=np.float64).reshape(-1, 3)
    idx_est, idx_gt = associate_stamps(stamps_est_ns, stamps_gt_ns, max_diff_ns)
    return est[idx_est], gt[idx_gt]


def _empty_report(reason: str, keys: tuple[str, ...]) -> dict[str, float]:
    _log.warning("metric not computed: %s", reason)
    return {**dict.fromkeys(keys, float("nan")), "n": 0.0}


def ate_se2(
    stamps_est_ns: ArrayLike,
    est_xyt: ArrayLike,
    stamps_gt_ns: ArrayLike,
    gt_xyt: ArrayLike,
    align: Alignment = "se2",
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
) -> dict[str, float]:
    """Absolute trajectory error of a planar estimate against planar ground truth.

    Stamps are associated as evo does, the estimate is aligned by the planar Umeyama fit
    (``"se2"``; ``"sim2"`` adds scale, ``"none"`` compares raw), then per-pose errors are
    taken. Equals ``evo_ape tum GT EST -a --project_to_plane xy`` for planar data.

    Args:
        stamps_est_ns: ``(N,)`` estimate stamps, ns.
        est_xyt: ``(N, 3)`` estimated poses.
        stamps_gt_ns: ``(M,)`` ground-truth stamps, ns.
        gt_xyt: ``(M, 3)`` ground-truth poses.
        align: ``"se2"``, ``"sim2"`` or ``"none"``.
        max_diff_ns: association tolerance, ns.

    Returns:
        Translation statistics in metres (``rmse, mean, median, std, min, max, sse``),
        heading statistics in degrees (the same names prefixed ``rot_deg_``) and ``n``
        (matched poses). With fewer than 2 matches every statistic is NaN and ``n`` is 0.
    """
    keys = STAT_KEYS + tuple(f"rot_deg_{k}" for k in STAT_KEYS)
    est, gt = _associated_planar(stamps_est_ns, est_xyt, stamps_gt_ns, gt_xyt, max_diff_ns)
    if len(est) < 2:
        return _empty_report(f"ATE needs 2 stamp-matched poses, found {len(est)}", keys)
    if align not in ("none", "se2", "sim2"):
        raise ValueError(f"planar ATE aligns with 'none', 'se2' or 'sim2', not {align!r}")
    est_xyz, est_rot = planar_to_3d(est)
    gt_xyz, gt_rot = planar_to_3d(gt)
    est_xyz, est_rot = align_poses(est_xyz, est_rot, gt_xyz, align)
    trans = ape_errors(gt_xyz, gt_rot, est_xyz, est_rot, "trans_m")
    rot = ape_errors(gt_xyz, gt_rot, est_xyz, est_rot, "angle_deg")
    return {**error_stats(trans), **_prefixed(error_stats(rot), "rot_deg_"), "n": float(len(est))}


def rpe_se2(
    stamps_est_ns: ArrayLike,
    est_xyt: ArrayLike,
    stamps_gt_ns: ArrayLike,
    gt_xyt: ArrayLike,
    delta: float = 1,
    unit: DeltaUnit = "frames",
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
    pairs_from: PairSource = "estimate",
) -> dict[str, float]:
    """Relative pose error of a planar estimate against planar ground truth (unaligned).

    Args:
        stamps_est_ns: ``(N,)`` estimate stamps, ns.
        est_xyt: ``(N, 3)`` estimated poses.
        stamps_gt_ns: ``(M,)`` ground-truth stamps, ns.
        gt_xyt: ``(M, 3)`` ground-truth poses.
        delta: pair step, frames of the associated sequence or metres of path.
        unit: ``"frames"`` or ``"m"``.
        max_diff_ns: association tolerance, ns.
        pairs_from: trajectory whose path selects the pairs (evo: the estimate).

    Returns:
        Translation statistics in metres, rotation statistics in degrees (prefixed
        ``rot_deg_``) and ``n`` (pairs). With no pair every statistic is NaN and ``n`` is 0.
    """
    keys = STAT_KEYS + tuple(f"rot_deg_{k}" for k in STAT_KEYS)
    est, gt = _associated_planar(stamps_est_ns, est_xyt, stamps_gt_ns, gt_xyt, max_diff_ns)
    est_xyz, est_rot = planar_to_3d(est)
    gt_xyz, gt_rot = planar_to_3d(gt)
    pair_i, pair_j = rpe_pair_indices(est_xyz if pairs_from == "estimate" else gt_xyz, delta, unit)
    if pair_i.size == 0:
        return _empty_report(f"RPE found no pose pair {delta} {unit} apart", keys)
    trans = rpe_errors(gt_xyz, gt_rot, est_xyz, est_rot, pair_i, pair_j, "trans_m")
    rot = rpe_errors(gt_xyz, gt_rot, est_xyz, est_rot, pair_i, pair_j, "angle_deg")
    return {
        **error_stats(trans),
        **_prefixed(error_stats(rot), "rot_deg_"),
        "n": float(pair_i.size),
    }


# --------------------------------------------------------------------------- relations
def poses_at_stamps(
    stamps_ns: ArrayLike,
    poses_xyt: ArrayLike,
    query_ns: ArrayLike,
    lookup: Lookup = "interpolate",
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Poses of a stamped planar trajectory at query stamps.

    ``"interpolate"``: the pose with that exact stamp, else the interpolation
    (``se2.interpolate``: translation linear, heading along the short arc) of the two poses
    around it; queries outside the trajectory's time span are invalid. ``"nearest"``: the pose
    with the nearest stamp, valid within ``max_diff_ns``. Duplicate stamps keep the first pose.

    Args:
        stamps_ns: ``(N,)`` int64 stamps of the trajectory.
        poses_xyt: ``(N, 3)`` poses.
        query_ns: ``(M,)`` int64 query stamps.
        lookup: ``"interpolate"`` or ``"nearest"``.
        max_diff_ns: tolerance of ``"nearest"``, ns.

    Returns:
        ``(poses (M, 3), valid (M,) bool)``; invalid rows are NaN.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    query = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    out = np.full((query.size, 3), np.nan)
    if stamps.size == 0:
        return out, np.zeros(query.size, dtype=bool)
    stamps, first = np.unique(stamps, return_index=True)
    poses = poses[first]
    if lookup == "nearest":
        idx_q, idx_pose = _nearest_matches(query, stamps, max_diff_ns)
        out[idx_q] = poses[idx_pose]
        valid = np.zeros(query.size, dtype=bool)
        valid[idx_q] = True
        return out, valid
    if lookup != "interpolate":
        raise ValueError(f"unknown lookup {lookup!r}")
    hi = np.searchsorted(stamps, query, side="left")
    exact = (hi < stamps.size) & (stamps[np.minimum(hi, stamps.size - 1)] == query)
    inside = (hi > 0) & (hi < stamps.size)
    valid = exact | inside
    hi_v = np.clip(hi, 1, max(stamps.size - 1, 1))
    lo_v = hi_v - 1
    if stamps.size > 1:
        span = (stamps[hi_v] - stamps[lo_v]).astype(np.float64)
        alpha = (query - stamps[lo_v]).astype(np.float64) / span
        out[inside] = se2.interpolate(poses[lo_v[inside]], poses[hi_v[inside]], alpha[inside])
    out[exact] = poses[hi[exact]]
    return out, valid


def relations_errors(
    stamps_est_ns: ArrayLike,
    est_xyt: ArrayLike,
    stamps1_ns: ArrayLike,
    stamps2_ns: ArrayLike,
    rel_xyt: ArrayLike,
    lookup: Lookup = "interpolate",
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Per-relation error ``e = rel^-1 (x1^-1 x2)`` of an estimate (Kümmerle et al. 2009).

    Args:
        stamps_est_ns: ``(N,)`` estimate stamps, ns.
        est_xyt: ``(N, 3)`` estimated poses.
        stamps1_ns: ``(M,)`` stamps of the reference pose of each relation.
        stamps2_ns: ``(M,)`` stamps of the related pose.
        rel_xyt: ``(M, 3)`` pose at stamp 2 in the frame of the pose at stamp 1.
        lookup: how estimate poses are found at the stamps (see ``poses_at_stamps``).
        max_diff_ns: tolerance of the ``"nearest"`` lookup, ns.

    Returns:
        ``(trans_m (M,), rot_rad (M,), valid (M,))``: translational error (the norm of e's
        translation, m) and absolute rotational error (|angle of e|, rad); NaN where a pose
        could not be looked up.
    """
    x1, ok1 = poses_at_stamps(stamps_est_ns, est_xyt, stamps1_ns, lookup, max_diff_ns)
    x2, ok2 = poses_at_stamps(stamps_est_ns, est_xyt, stamps2_ns, lookup, max_diff_ns)
    valid = ok1 & ok2
    rel = np.asarray(rel_xyt, dtype=np.float64).reshape(-1, 3)
    trans = np.full(valid.size, np.nan)
    rot = np.full(valid.size, np.nan)
    if np.any(valid):
        err = se2.between(rel[valid], se2.between(x1[valid], x2[valid]))
        trans[valid] = np.hypot(err[:, 0], err[:, 1])
        rot[valid] = np.abs(err[:, 2])
    return trans, rot, valid


def _mean_std(values: FloatArray, name: str) -> dict[str, float]:
    return {f"{name}_mean": float(np.mean(values)), f"{name}_std": float(np.std(values))}


def relations_error(
    stamps_est_ns: ArrayLike,
    est_xyt: ArrayLike,
    stamps1_ns: ArrayLike,
    stamps2_ns: ArrayLike,
    rel_xyt: ArrayLike,
    lookup: Lookup = "interpolate",
    max_diff_ns: int = DEFAULT_MAX_DIFF_NS,
) -> dict[str, float]:
    """Relations error of Kümmerle et al. 2009: mean and std of the per-relation errors.

    Args:
        stamps_est_ns: ``(N,)`` estimate stamps, ns.
        est_xyt: ``(N, 3)`` estimated poses.
        stamps1_ns: ``(M,)`` first stamps of the relations.
        stamps2_ns: ``(M,)`` second stamps.
        rel_xyt: ``(M, 3)`` relations (pose 2 in frame 1).
        lookup: ``"interpolate"`` (default) or ``"nearest"``.
        max_diff_ns: tolerance of ``"nearest"``, ns.

    Returns:
        ``trans_mean/std`` (m), ``trans_sq_mean/std`` (m²), ``rot_rad_mean/std``,
        ``rot_rad_sq_mean/std`` (rad²), ``rot_deg_mean/std``, ``rot_deg_sq_mean/std`` (deg²),
        ``trans_max`` (m), ``rot_deg_max``, ``n`` (relations used), ``n_skipped`` (relations
        whose stamps the estimate does not cover). Std has ddof = 0.
    """
    trans, rot, valid = relations_errors(
        stamps_est_ns, est_xyt, stamps1_ns, stamps2_ns, rel_xyt, lookup, max_diff_ns
    )
    n_skipped = int(valid.size - np.count_nonzero(valid))
    if n_skipped:
        _log.warning("relations error: %d of %d relations not covered", n_skipped, valid.size)
    names = ("trans", "trans_sq", "rot_rad", "rot_rad_sq", "rot_deg", "rot_deg_sq")
    if not np.any(valid):
        keys = (*(f"{n}_{s}" for n in names for s in ("mean", "std")), "trans_max", "rot_deg_max")
        report = _empty_report("no relation is covered by the estimate", keys)
        return {**report, "n_skipped": float(n_skipped)}
    trans, rot_rad = trans[valid], rot[valid]
    rot_deg = np.rad2deg(rot_rad)
    report: dict[str, float] = {}
    for name, values in zip(
        names, (trans, trans**2, rot_rad, rot_rad**2, rot_deg, rot_deg**2), strict=True
    ):
        report.update(_mean_std(values, name))
    report.update(
        trans_max=float(np.max(trans)),
        rot_deg_max=float(np.max(rot_deg)),
        n=float(trans.size),
        n_skipped=float(n_skipped),
    )
    return report
