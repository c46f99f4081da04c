"""What a replay is given and gives back: options, solves, input counts, the result.

Also the input roles, their message types, the exit codes and the output file
names. Apart from :mod:`posegraph_ros.offline.replay` so that ``report`` and
``plot`` read a result without importing the replay (which imports them).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config
from posegraph_ros.core.graph import PoseGraph
from posegraph_ros.driver.gnss_input import GnssInput
from posegraph_ros.driver.session import LIVE_PUBLISH_PERIOD_SEC
from posegraph_ros.offline import bags

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

EXIT_OK = 0
EXIT_USAGE = 2
# An input topic (odometry, loop closures, priors) had messages and none was accepted.
EXIT_NOTHING_ACCEPTED = 3

ODOMETRY = "odometry"
LOOP_CLOSURE = "loop_closure"
POSE_PRIOR = "pose_prior"
GROUND_TRUTH = "ground_truth"
GPS_FIX = "gps_fix"
ROLES = (ODOMETRY, LOOP_CLOSURE, POSE_PRIOR, GROUND_TRUTH, GPS_FIX)
INPUT_ROLES = (ODOMETRY, LOOP_CLOSURE, POSE_PRIOR)  # the graph's inputs (also its kind names)
# The topic of the nav_msgs/Odometry-convention closures (loop_closure_odom_topic):
# a second topic of the loop-closure role, so its closures count as loop closures.
LOOP_CLOSURE_ODOM = "loop_closure_odom"
TOPIC_ROLES = {**{role: role for role in ROLES}, LOOP_CLOSURE_ODOM: LOOP_CLOSURE}
# Closures are read by their message type on either topic (the bundled bags carry the
# Odometry convention on /loop_closures).
CLOSURE_TYPES = (bags.LOOP_CLOSURE, bags.ODOMETRY)
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    ODOMETRY: (bags.ODOMETRY,),
    LOOP_CLOSURE: CLOSURE_TYPES,
    LOOP_CLOSURE_ODOM: CLOSURE_TYPES,
    POSE_PRIOR: (bags.POSE_WITH_COVARIANCE_STAMPED,),
    GROUND_TRUTH: (bags.ODOMETRY, bags.POSE_WITH_COVARIANCE_STAMPED),
    GPS_FIX: (bags.NAVSATFIX,),
}

TRAJECTORY_FILE = "trajectory.tum"
TRAJECTORY_FULL_FILE = "trajectory_full.tum"  # corrected pose at every odometry stamp
ODOMETRY_FILE = "odometry.tum"
GROUND_TRUTH_FILE = "ground_truth.tum"
GRAPH_FILE = "graph.g2o"
REPORT_FILE = "report.json"
PLOT_FILE = "trajectory.png"
OUTPUT_BAG_DIR = "output_bag"


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay and where to write.

    Attributes:
        bag: rosbag2 directory (or ROS 1 ``.bag``).
        out_dir: output directory (created).
        config: back-end parameters.
        params_file: the parameter files ``config`` came from (", "-joined), for the report.
        topics: ``{role: absolute topic or None}`` for the roles in ``ROLES`` and
            ``LOOP_CLOSURE_ODOM`` (the Odometry-convention closure topic).
        duration_sec: replay only this much bag time from the start; None = all.
        output_bag: write ``output_bag/``.
        markers: write ``graph_markers`` into the output bag.
        plot: write ``trajectory.png``.
        progress: progress bar on/off; None = only when stderr is a TTY.
        live_publish_period_sec: bag time between estimate publishes as inputs
            arrive (the node's live-publish throttle); 0 = only after solves.
    """

    bag: Path
    out_dir: Path
    config: Config
    params_file: str | None
    topics: dict[str, str | None]
    duration_sec: float | None = None
    output_bag: bool = True
    markers: bool = True
    plot: bool = True
    progress: bool | None = None
    live_publish_period_sec: float = LIVE_PUBLISH_PERIOD_SEC


@dataclass(frozen=True)
class SolveEntry:
    """One solve of the replay.

    Attributes:
        log_time_ns: bag time at which it ran.
        trigger: ``timer``, ``loop_closure`` or ``final``.
        time_s: solver wall time (s).
        iterations: solver iterations.
        initial_chi2: chi2 at the warm start.
        final_chi2: chi2 of the result.
        applied: the result replaced the estimate.
        reason: stop reason, or why it was not applied.
        num_poses: poses solved.
        num_factors: factors solved.
    """

    log_time_ns: int
    trigger: str
    time_s: float
    iterations: int
    initial_chi2: float
    final_chi2: float
    applied: bool
    reason: str
    num_poses: int
    num_factors: int


@dataclass
class InputStats:
    """What the replay saw per role, beyond the Backend's own counters.

    Attributes:
        seen: messages read per role.
        decode_rejected: per role, adapter error code -> count (never reached the Backend).
        zero_pose_odometry: odometry messages whose pose is exactly (0, 0, 0).
        moving_twist_odometry: of those, the ones with a non-zero twist (velocity-only odometry).
    """

    seen: Counter[str] = field(default_factory=Counter)
    decode_rejected: dict[str, Counter[str]] = field(
        default_factory=lambda: {role: Counter() for role in ROLES}
    )
    zero_pose_odometry: int = 0
    moving_twist_odometry: int = 0


@dataclass
class ReplayResult:
    """Everything the artifacts and the report are made of.

    Attributes:
        backend: the Backend after the final solve.
        graph: its final graph (snapshot).
        order: ``(N,)`` graph indices in stamp order (the keyframes' order).
        odom_xyt: ``(N, 3)`` odom-frame pose of each graph pose (graph index order).
        gt_stamps_ns: ``(G,)`` ground-truth stamps (empty without ``--gt-topic``).
        gt_xyt: ``(G, 3)`` ground-truth poses.
        solves: every solve in bag-time order.
        stats: input statistics.
        messages: messages replayed.
        first_log_ns: log time of the first replayed message (0 if none).
        last_log_ns: log time of the last replayed message (0 if none).
        wall_time_s: wall time of the replay loop and final solve (s).
        summary: the bag's index summary.
        output_counts: messages written per output-bag topic.
        warnings: user-facing warnings collected during the run.
        read_error: why reading stopped early, None when the whole bag was read.
    """

    backend: Backend
    graph: PoseGraph
    order: IntArray
    odom_xyt: FloatArray
    gt_stamps_ns: IntArray
    gt_xyt: FloatArray
    solves: list[SolveEntry]
    stats: InputStats
    messages: int
    first_log_ns: int
    last_log_ns: int
    wall_time_s: float
    summary: bags.BagSummary
    output_counts: dict[str, int]
    warnings: list[str]
    read_error: str | None = None
    gnss: GnssInput | None = None  # the fix intake (counts, datum) when gps_topic is set

    def unaccepted_inputs(self) -> list[str]:
        """Input roles whose topic had messages of which none was accepted."""
        accepted = self.backend.diagnostics()["accepted"]
        roles = [r for r in INPUT_ROLES if self.stats.seen[r] and not accepted.get(r, 0)]
        # Fixes become priors: the fix topic counts as unaccepted when none was taken in.
        if self.gnss is not None and self.gnss.counts["seen"] and not self.gnss.counts["taken"]:
            roles.append(GPS_FIX)
        return roles

    @property
    def stamps_ns(self) -> IntArray:
        """``(N,)`` keyframe stamps in stamp order."""
        return self.graph.stamps_ns[self.order]

    @property
    def optimized_xyt(self) -> FloatArray:
        """``(N, 3)`` optimized keyframe poses (map frame) in stamp order."""
        return self.graph.poses_xyt[self.order]

    @property
    def odometry_xyt(self) -> FloatArray:
        """``(N, 3)`` raw odometry poses (odom frame) at the keyframes, in stamp order."""
        return self.odom_xyt[self.order]
