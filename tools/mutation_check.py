"""Planted-bug check of the test suite: do the tests catch these mutants?

Each mutant is one textual edit of a core module (a sign, a missing term, a
wrong frame, a dropped check) that a correct test suite must reject. For every
mutant the script copies nothing new: it applies the edit to a temporary copy
of the repository made once at start, runs the test files that cover the
module there (``pytest -x``, the copy's sources first on the path), records
whether a test failed ("killed") or all passed ("survived"), and restores the
file. It prints the survival rate and the survivors. Not part of ``make test``.

    .venv/bin/python tools/mutation_check.py            # all mutants (~10-20 min on 2 cores)
    .venv/bin/python tools/mutation_check.py --list     # what would run
    .venv/bin/python tools/mutation_check.py --only replay.no_immediate_solve

Exit code 0 when every mutant was killed, 1 when some survived, 2 when the
unmutated copy fails its tests (the check means nothing then).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
# Copied into the temporary repository (the venv is used from where it is).
COPIED = ("posegraph_ros", "msg_adapters", "test", "bags", "config", "tools", "setup.cfg")
TIMEOUT_SEC = 900.0

# Test selections (pytest arguments, relative to the repository root).
SE2 = ("test/test_se2.py", "test/test_solver.py", "test/test_split_covariance.py")
SOLVER = ("test/test_solver.py", "test/test_reference_optima.py", "test/test_robust.py")
BACKEND = (
    "test/test_split_covariance.py",
    "test/test_latest_pose.py",
    "test/test_backend.py",
    "test/test_backend_units.py",
    "test/test_bad_input.py",
    "test/test_backend_safety.py",
    "test/test_time_handling.py",
    "test/test_log_throttle.py",
)
GATING = ("test/test_backend.py", "test/test_robust.py")
REPLAY = (
    "test/test_replay_triggers.py",
    "test/test_session.py",
    "test/test_replay_ground_truth.py",
    "test/test_replay.py",
    "-k",
    "not full_replay",
)
NODE = ("test/test_node_promises.py", "test/test_session.py", "test/test_node.py")


@dataclass(frozen=True)
class Mutant:
    """One planted bug: replace ``old`` (must occur exactly once) by ``new`` in ``path``.

    ``more``: further ``(old, new)`` edits of the same file belonging to the same bug.
    """

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    more: tuple[tuple[str, str], ...] = ()

    def edits(self) -> tuple[tuple[str, str], ...]:
        """Every ``(old, new)`` pair of the mutant."""
        return ((self.old, self.new), *self.more)

    def apply(self, text: str) -> str:
        """``text`` with every edit made."""
        for old, new in self.edits():
            text = text.replace(old, new)
        return text


MUTANTS: tuple[Mutant, ...] = (
    # ---------------------------------------------------------------- se2
    Mutant(
        "se2.compose_y_sign",
        "posegraph_ros/core/se2.py",
        "out[:, 1] = a_arr[:, 1] + s * b_arr[:, 0] + c * b_arr[:, 1]",
        "out[:, 1] = a_arr[:, 1] - s * b_arr[:, 0] + c * b_arr[:, 1]",
        SE2,
    ),
    Mutant(
        "se2.between_y_sign",
        "posegraph_ros/core/se2.py",
        "out[:, 1] = -s * dx + c * dy",
        "out[:, 1] = s * dx + c * dy",
        SE2,
    ),
    Mutant(
        "se2.wrap_keeps_minus_pi",
        "posegraph_ros/core/se2.py",
        "return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)",
        "return wrapped",
        SE2,
    ),
    Mutant(
        "factors.jacobian_lever_arm_sign",
        "posegraph_ros/core/factors.py",
        "ji[:, 0, 2] = cz * ty - sz * tx",
        "ji[:, 0, 2] = cz * ty + sz * tx",
        SE2,
    ),
    Mutant(
        "se2.interpolate_long_arc",
        "posegraph_ros/core/se2.py",
        "out[:, 2] = wrap_angle(a_arr[:, 2] + alpha * wrap_angle(b_arr[:, 2] - a_arr[:, 2]))",
        "out[:, 2] = wrap_angle(a_arr[:, 2] + alpha * (b_arr[:, 2] - a_arr[:, 2]))",
        SE2,
    ),
    # ------------------------------------------------------------- solver
    Mutant(
        "factors.hessian_lever_arm_sign",
        "posegraph_ros/core/factors.py",
        "    h[20] += a * q0\n",
        "    h[20] -= a * q0\n",
        SOLVER,
    ),
    Mutant(
        "factors.gradient_angle_sign",
        "posegraph_ros/core/factors.py",
        "    g[2] -= v2\n",
        "    g[2] += v2\n",
        SOLVER,
    ),
    Mutant(
        "factors.huber_weight_of_chi2",
        "posegraph_ros/core/factors.py",
        "weights = np.where(inside, 1.0, scale / np.maximum(r, 1e-300))",
        "weights = np.where(inside, 1.0, scale / np.maximum(s, 1e-300))",
        SOLVER,
    ),
    Mutant(
        "factors.cauchy_weight_scale",
        "posegraph_ros/core/factors.py",
        "return 1.0 / (1.0 + s / c2), c2 * np.log1p(s / c2)",
        "return 1.0 / (1.0 + s / scale), c2 * np.log1p(s / c2)",
        SOLVER,
    ),
    # ---------------------------------------------------------- keyframes
    Mutant(
        "covariance.split_unrotated",
        "posegraph_ros/backend/covariance.py",
        "cov_pb = (1.0 - fraction) * reframe_covariance(cov_ab, float(z_ap[2]))",
        "cov_pb = (1.0 - fraction) * cov_ab",
        BACKEND,
    ),
    Mutant(
        "covariance.compound_lever_arm_sign",
        "posegraph_ros/backend/covariance.py",
        "[1.0, 0.0, -lever_y, c, -s, 0.0],",
        "[1.0, 0.0, lever_y, c, -s, 0.0],",
        BACKEND,
    ),
    Mutant(
        "keyframes.split_fraction_without_rotation",
        "posegraph_ros/backend/keyframes.py",
        "(travel_p[0] - travel_a[0]) + _METRES_PER_RADIAN * (travel_p[1] - travel_a[1])",
        "(travel_p[0] - travel_a[0]) + 0.0 * (travel_p[1] - travel_a[1])",
        BACKEND,
    ),
    Mutant(
        "keyframes.keyframe_on_left_turns_only",
        "posegraph_ros/backend/keyframes.py",
        "abs(rel_xyt[2]) >= min_r - _THRESHOLD_SLACK",
        "rel_xyt[2] >= min_r - _THRESHOLD_SLACK",
        BACKEND,
    ),
    Mutant(
        "covariance.motion_yaw_per_rad_coefficient",
        "posegraph_ros/backend/covariance.py",
        "+ (config.motion_sigma_yaw_per_rad * rotation_rad) ** 2",
        "+ (config.motion_sigma_yaw_per_m * rotation_rad) ** 2",
        BACKEND,
    ),
    Mutant(
        "covariance.information_frame_transposed",
        "posegraph_ros/backend/covariance.py",
        "info = np.linalg.inv(np.swapaxes(t, -1, -2) @ cov_xyt @ t)",
        "info = np.linalg.inv(t @ cov_xyt @ np.swapaxes(t, -1, -2))",
        BACKEND,
    ),
    # ------------------------------------------------------- back end
    Mutant(
        "latest_pose.uncompounded",
        "posegraph_ros/backend/outputs.py",
        "    return stamp, se2.compose(tail_map, rel), cov\n",
        "    return stamp, se2.compose(tail_map, rel), tail_cov.copy()\n",
        BACKEND,
    ),
    Mutant(
        "outputs.map_to_odom_order",
        "posegraph_ros/backend/outputs.py",
        "return se2.compose(poses_xyt[tail], se2.inverse(odom_xyt[tail]))",
        "return se2.compose(se2.inverse(odom_xyt[tail]), poses_xyt[tail])",
        BACKEND,
    ),
    Mutant(
        "odometry.step_composed_from_the_new_pose",
        "posegraph_ros/backend/odometry_covariance.py",
        "so_far = se2.between_scalar(tail_odom_xyt, prev_odom_xyt)",
        "so_far = se2.between_scalar(tail_odom_xyt, pose_xyt)",
        BACKEND,
    ),
    Mutant(
        "stamps.split_fraction_swapped",
        "posegraph_ros/backend/stamps.py",
        "cov_ap, cov_pb = cv.split_covariance(cov_ab, z_ap, fraction)",
        "cov_ap, cov_pb = cv.split_covariance(cov_ab, z_ap, 1.0 - fraction)",
        BACKEND,
    ),
    Mutant(
        "odom_buffer.interpolation_reversed",
        "posegraph_ros/backend/odom_buffer.py",
        "alpha = (stamp_ns - t0) / (t1 - t0)",
        "alpha = (t1 - stamp_ns) / (t1 - t0)",
        BACKEND,
    ),
    Mutant(
        "odom_buffer.signed_rotation_travel",
        "posegraph_ros/backend/odom_buffer.py",
        "self.total_rotation_rad += abs(dyaw)",
        "self.total_rotation_rad += dyaw",
        BACKEND,
    ),
    Mutant(
        "backend.settles_unconverged",
        "posegraph_ros/backend/backend.py",
        "if not problem and result.reason in _CONVERGED_REASONS:",
        "if not problem:",
        BACKEND,
    ),
    Mutant(
        "backend.immediate_solve_ignores_config",
        "posegraph_ros/backend/backend.py",
        "return self._config.optimize_on_loop_closure and self._inputs.loop_since_solve",
        "return self._inputs.loop_since_solve",
        (*BACKEND, "test/test_replay_triggers.py"),
    ),
    Mutant(
        "ledger.throttle_never_rearms",
        "posegraph_ros/backend/inputs.py",
        "if now - last >= self.throttle_sec:",
        "if last == -math.inf:",
        BACKEND,
    ),
    Mutant(
        "solve.keeps_a_chi2_raising_result",
        "posegraph_ros/backend/solve.py",
        "if math.isfinite(initial) and final > initial + 1e-9 * max(1.0, abs(initial)):",
        "if False:",
        BACKEND,
    ),
    Mutant(
        "solve.new_poses_left_at_odometry",
        "posegraph_ros/backend/solve.py",
        "poses_xyt[targets] = se2.compose(poses_xyt[anchors], rel)",
        "poses_xyt[targets] = odom_xyt[targets]",
        BACKEND,
    ),
    Mutant(
        "validation.pitch_not_checked",
        "posegraph_ros/backend/checks.py",
        "if abs(roll) > limit or abs(pitch) > limit:",
        "if abs(roll) > limit:",
        BACKEND,
    ),
    Mutant(
        "initialization.chordal_rotation_sign",
        "posegraph_ros/core/initialization.py",
        "eye, -se2.rot2(z[:, 2]), kappa,",
        "eye, -se2.rot2(-z[:, 2]), kappa,",
        ("test/test_initialization.py", "test/test_reference_optima.py"),
    ),
    # Written without looking at the tests first (the others were, partly).
    Mutant(
        "association.only_x_range_checked",
        "posegraph_ros/backend/status.py",
        "if abs(pose[0]) > MAX_COORDINATE_M or abs(pose[1]) > MAX_COORDINATE_M:",
        "if abs(pose[0]) > MAX_COORDINATE_M:",
        BACKEND,
    ),
    Mutant(
        "association.queue_one_over_size",
        "posegraph_ros/backend/status.py",
        "if len(self._items) >= self.max_size:",
        "if len(self._items) > self.max_size:",
        BACKEND,
    ),
    Mutant(
        "association.queue_timeout_doubled",
        "posegraph_ros/backend/status.py",
        "return self._pop(lambda it: now_ns - it.queued_at_ns > timeout_ns)",
        "return self._pop(lambda it: now_ns - it.queued_at_ns > 2 * timeout_ns)",
        BACKEND,
    ),
    Mutant(
        "inputs.self_loop_only_at_equal_stamps",
        "posegraph_ros/backend/inputs.py",
        "if kind == LOOP_CLOSURE and abs(si - sj) <= self.config.stamp_tolerance_sec * 1e9:",
        "if kind == LOOP_CLOSURE and si == sj:",
        BACKEND,
    ),
    Mutant(
        "inputs.no_future_stamp_check",
        "posegraph_ros/backend/inputs.py",
        "if now > 0 and item.needed_stamp_ns - now > timeout_ns:",
        "if False:",
        BACKEND,
    ),
    # ------------------------------------------------------------ gating
    Mutant(
        "gating.no_cross_covariance",
        "posegraph_ros/core/gating.py",
        "            both_free = (slot[ends[a]] >= 0) & (slot[ends[b]] >= 0)\n",
        "            if a != b:\n                continue\n"
        "            both_free = (slot[ends[a]] >= 0) & (slot[ends[b]] >= 0)\n",
        GATING,
    ),
    Mutant(
        "gating.no_pose_uncertainty",
        "posegraph_ros/core/gating.py",
        "total = np.linalg.inv(info_xyt[k]) + cov_poses[k]",
        "total = np.linalg.inv(info_xyt[k])",
        GATING,
    ),
    # ------------------------------------------------------------ replay
    Mutant(
        "session.no_immediate_solve_in_replay",
        "posegraph_ros/driver/session.py",
        '            else:\n                self.solve("loop_closure", now_ns)\n',
        "            else:\n                pass\n",
        REPLAY,
    ),
    # -------------------------------------------------------------- node
    Mutant(
        "session.pause_allows_closure_solve",
        "posegraph_ros/driver/session.py",
        "        if self.backend.wants_immediate_solve and not self.paused:\n",
        "        if self.backend.wants_immediate_solve:\n",
        NODE,
        more=(
            (
                "if self.paused or not self.backend.wants_immediate_solve:",
                "if not self.backend.wants_immediate_solve:",
            ),
        ),
    ),
    Mutant(
        "session.no_live_throttle",
        "posegraph_ros/driver/session.py",
        "live_due = last is None or steady_ns - last >= self._live_period_ns",
        "live_due = True",
        NODE,
    ),
    Mutant(
        "node.no_trailing_publish",
        "posegraph_ros/ros/node.py",
        "        self.session.flush(self._now_ns())\n",
        "        pass\n",
        NODE,
    ),
    Mutant(
        "node_outputs.path_without_subscribers",
        "posegraph_ros/ros/node_outputs.py",
        "        if self.path.get_subscription_count() > 0:\n",
        "        if True:\n",
        NODE,
    ),
)


def copy_repository(dest: Path, tests_from: str | None = None) -> None:
    """The files the tests need, without the venv, build outputs or git.

    ``tests_from``: take ``test/`` from this git revision instead (to compare
    an older suite against the same mutants).
    """
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "replay_out")
    for name in COPIED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        elif src.exists():
            shutil.copy2(src, dest / name)
    if tests_from:
        shutil.rmtree(dest / "test")
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", tests_from, "test"],
            check=True,
            capture_output=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def existing(root: Path, tests: tuple[str, ...]) -> tuple[str, ...]:
    """``tests`` without the test files ``root`` does not have (an older suite)."""
    return tuple(t for t in tests if not t.endswith(".py") or (root / t).exists())


def run_tests(root: Path, tests: tuple[str, ...]) -> tuple[bool, float, str]:
    """``(passed, seconds, last output line)`` of pytest on ``tests`` in ``root``."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    env = {**os.environ, "PYTHONPATH": str(root), "PYTHONDONTWRITEBYTECODE": "1"}
    started = time.monotonic()
    try:
        proc = subprocess.run(
            cmd, cwd=root, env=env, capture_output=True, text=True, timeout=TIMEOUT_SEC
        )
    except subprocess.TimeoutExpired:
        return False, time.monotonic() - started, f"timeout after {TIMEOUT_SEC:.0f} s"
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    return proc.returncode == 0, time.monotonic() - started, lines[-1] if lines else ""


def main(argv: list[str] | None = None) -> int:
    """Run the mutants; print one line each, then the survival rate and the survivors."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--skip-baseline", action="store_true", help="trust the unmutated run")
    parser.add_argument(
        "--tests-from", metavar="REV", help="use test/ of this git revision (e.g. main)"
    )
    args = parser.parse_args(argv)
    mutants = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.only and len(mutants) != len(args.only):
        unknown = set(args.only) - {m.name for m in mutants}
        parser.error(f"unknown mutant(s): {', '.join(sorted(unknown))}")
    if args.list:
        for m in mutants:
            print(f"{m.name:45s} {m.path}  tests: {' '.join(m.tests)}")
        return 0

    with tempfile.TemporaryDirectory(prefix="posegraph-mutants-") as tmp:
        root = Path(tmp)
        copy_repository(root, args.tests_from)
        mutants = [dataclasses.replace(m, tests=existing(root, m.tests)) for m in mutants]
        for m in mutants:  # every edit must apply to the current sources
            text = (root / m.path).read_text()
            for old, _ in m.edits():
                if text.count(old) != 1:
                    print(
                        f"mutant {m.name}: pattern found {text.count(old)} times in {m.path}",
                        file=sys.stderr,
                    )
                    return 2
        if not args.skip_baseline:
            selections = sorted(
                {m.tests for m in mutants if any(t.endswith(".py") for t in m.tests)}
            )
            for tests in selections:
                ok, secs, last = run_tests(root, tests)
                print(f"baseline {' '.join(tests)}: {'pass' if ok else 'FAIL'} ({secs:.0f} s)")
                if not ok:
                    print(f"  {last}", file=sys.stderr)
                    return 2
        survivors: list[Mutant] = []
        for n, m in enumerate(mutants, 1):
            path = root / m.path
            original = path.read_text()
            path.write_text(m.apply(original))
            try:
                if any(t.endswith(".py") for t in m.tests):
                    passed, secs, last = run_tests(root, m.tests)
                else:  # an older suite without any of the covering files
                    passed, secs, last = True, 0.0, "no test file"
            finally:
                path.write_text(original)
            verdict = "SURVIVED" if passed else "killed"
            print(f"[{n:2d}/{len(mutants)}] {m.name:45s} {verdict:8s} {secs:5.0f} s  {last}")
            if passed:
                survivors.append(m)
    rate = len(survivors) / len(mutants)
    print(
        f"\n{len(mutants) - len(survivors)} of {len(mutants)} mutants killed; "
        f"survival rate {rate:.1%}"
    )
    for m in survivors:
        print(f"  survivor: {m.name} ({m.path}: {m.old.strip()!r} -> {m.new.strip()!r})")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
