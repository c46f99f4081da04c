"""The back end's trajectory: keyframe chain, odometry per pose, buffer and latest state.

A :class:`Trajectory` owns the pose side of the graph: which graph poses are
keyframes in stamp order, the odom-frame pose and running travel of each, the
recent odometry, the newest message, and the covariances of the open segment
and of the newest keyframe. It makes keyframes (odometry factors, gaps) and
turns a stamp into a graph pose (exact, nearest, or interpolated and inserted).

No locking here: the :class:`~posegraph_ros.backend.Backend` holds its lock
around every call and is told of each structure change through
``on_structure_change``. Stamps are integer nanoseconds; poses are ``[x, y, theta]``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import keyframes as kf
from posegraph_ros.backend import maps, outputs, prior_axes
from posegraph_ros.backend import odometry_covariance as odometry
from posegraph_ros.backend import stamps as backend_stamps
from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.backend.odom_buffer import OdomBuffer
from posegraph_ros.backend.solve import place_new_poses
from posegraph_ros.backend.status import LoopEdges, RejectedLog
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.growable import grow_fields

FloatArray = NDArray[np.float64]
_INITIAL_CAPACITY = 64  # rows of the per-pose arrays before the first doubling


class Trajectory:
    """Keyframes of one graph with the odometry behind them.

    Attributes:
        graph: the pose graph (replaced only by :meth:`restore`).
        chain: its live poses in stamp order with the odometry factors between them.
        map: the other poses (loaded or frozen maps, ``backend_maps``), found by stamp.
        first_prior: ``(pose_xyt (3,), cov_xyt (3, 3))`` the next first keyframe is
            placed at with a prior (an initial pose in a loaded map), else None.
        buffer: recent odometry, for poses at arbitrary stamps.
        latest_stamp_ns: stamp of the newest accepted odometry, None before any.
    """

    def __init__(self, config: BackendConfig, on_structure_change: Callable[..., None]) -> None:
        """Create an empty trajectory.

        Args:
            config: parameters (replace with :meth:`set_config`).
            on_structure_change: called once per pose or factor change it makes,
                with ``extension=True`` for a keyframe appended to the chain.
        """
        self.config = config
        self._touch = on_structure_change
        self.graph = PoseGraph()
        self.chain = kf.KeyframeChain()
        self.map = maps.MapPoses()
        self.first_prior: tuple[FloatArray, FloatArray] | None = None
        self.buffer = OdomBuffer(config.odom_buffer_size, round(config.odom_buffer_sec * 1e9))
        self.latest_stamp_ns: int | None = None
        self._odom_xyt = np.zeros((_INITIAL_CAPACITY, 3))  # odom pose of each graph pose
        self._travel = np.zeros((_INITIAL_CAPACITY, 2))  # running (distance_m, rotation_rad)
        self._latest_odom_xyt = np.zeros(3)
        self._latest_travel = np.zeros(2)
        self._open_cov = np.zeros((3, 3))  # message mode: covariance since the last keyframe
        self._tail_cov = np.zeros((3, 3))  # map covariance of the newest keyframe

    def set_config(self, config: BackendConfig) -> None:
        """Use new parameters from now on (the buffer's age limit follows)."""
        self.config = config
        self.buffer.max_age_ns = round(config.odom_buffer_sec * 1e9)

    def odom_poses(self) -> FloatArray:
        """``(N, 3)`` odom-frame pose of every graph pose (copy, graph index order)."""
        return self._odom_xyt[: self.graph.num_poses].copy()

    # ====================================================== growable arrays
    def _reserve(self, needed: int) -> None:
        grow_fields(self, ("_odom_xyt", "_travel"), needed)

    def _new_pose(
        self, map_xyt: FloatArray, stamp_ns: int, odom_xyt: FloatArray, travel: FloatArray
    ) -> int:
        index = self.graph.add_pose(map_xyt, stamp_ns)
        self._reserve(index + 1)
        self._odom_xyt[index] = odom_xyt
        self._travel[index] = travel
        return index

    # ============================================================ odometry
    def is_gap(self, stamp: int) -> bool:
        """True when odometry was silent before ``stamp`` for over ``max_odom_gap_sec``."""
        max_gap_ns = self.config.max_odom_gap_sec * 1e9
        prev = self.latest_stamp_ns
        return prev is not None and max_gap_ns > 0.0 and stamp - prev > max_gap_ns

    def ingest(
        self, stamp: int, pose: FloatArray, cov: FloatArray | None, across_gap: bool = False
    ) -> bool:
        """Buffer a valid message and make it a keyframe when due; True if it became one.

        Args:
            stamp: message stamp (ns), newer than :attr:`latest_stamp_ns`.
            pose: ``(3,)`` odom pose.
            cov: ``(3, 3)`` step covariance (``message`` mode), None otherwise.
            across_gap: :meth:`is_gap` held for ``stamp``; see :meth:`_end_segment_before_gap`.
        """
        if across_gap:
            self._end_segment_before_gap()
        prev_odom = self._latest_odom_xyt
        prev_travel = self._latest_travel
        travel = np.asarray(self.buffer.append(stamp, pose))
        first_message = self.latest_stamp_ns is None
        self.latest_stamp_ns = stamp
        self._latest_odom_xyt = pose
        self._latest_travel = travel
        if not len(self.chain):
            self._add_first_keyframe(stamp, pose, travel)
            return True
        if self.config.covariance_mode == "message" and not first_message:
            self._open_cov = odometry.accumulate_step(
                self.config,
                self._open_cov,
                self._odom_xyt[self.chain.tail_index],
                prev_odom,
                prev_travel,
                pose,
                travel,
                cov,
            )
        rel = se2.between_scalar(self._odom_xyt[self.chain.tail_index], pose)
        elapsed_ns = stamp - self.chain.tail_stamp_ns
        if not across_gap and not kf.is_keyframe_due(self.config, rel, elapsed_ns):
            return False
        self._add_keyframe(stamp, pose, travel, across_gap=across_gap)
        return True

    def _end_segment_before_gap(self) -> None:
        """End the keyframe segment at the last message before a gap.

        The motion across the gap is not measured (the robot may have been
        carried, the driver restarted), so it must not become an ordinary
        odometry factor: the message after the gap becomes a keyframe whose
        factor gets ``odom_gap_sigma_*`` added (a weak link keeps the graph
        connected for the solver). Making the last message before the gap a
        keyframe keeps the measured motion up to it at its full weight.
        """
        prev_stamp = int(self.latest_stamp_ns)
        if len(self.chain) and prev_stamp > self.chain.tail_stamp_ns:
            self._add_keyframe(prev_stamp, self._latest_odom_xyt, self._latest_travel)

    def _add_first_keyframe(self, stamp: int, pose: FloatArray, travel: FloatArray) -> None:
        """First keyframe at its odom pose, with the prior that fixes the gauge.

        With a pending :attr:`first_prior` (an initial pose in a loaded map) the
        keyframe is placed at that map pose instead, with that prior.
        """
        map_pose, cov = pose, odometry.first_prior_covariance(self.config)
        if self.first_prior is not None:
            map_pose, cov = self.first_prior
            self.first_prior = None
        index = self._new_pose(map_pose, stamp, pose, travel)
        self.graph.add_prior(index, map_pose, cv.information_from_covariance(cov, map_pose[2]))
        self.chain.append(stamp, index, -1)
        self._tail_cov = cov
        self._open_cov = np.zeros((3, 3))
        self._touch()

    def _add_keyframe(
        self, stamp: int, odom_xyt: FloatArray, travel: FloatArray, across_gap: bool = False
    ) -> int:
        """Append a keyframe after the tail, linked by an odometry factor; returns its index.

        ``across_gap`` weakens the factor by the ``odom_gap_sigma_*`` covariance.
        """
        tail = self.chain.tail_index
        z = se2.between_scalar(self._odom_xyt[tail], odom_xyt)
        segment_cov, self._open_cov = odometry.segment_covariance(
            self.config,
            tail_odom_xyt=self._odom_xyt[tail],
            tail_travel=self._travel[tail],
            tail_stamp_ns=self.chain.tail_stamp_ns,
            odom_xyt=odom_xyt,
            travel=travel,
            stamp_ns=stamp,
            open_cov=self._open_cov,
            latest_travel=self._latest_travel,
            latest_stamp_ns=self.latest_stamp_ns,
        )
        cov = odometry.factor_covariance(self.config, segment_cov, across_gap)
        tail_map = self.graph.poses_xyt[tail].copy()
        index = self._new_pose(se2.compose_scalar(tail_map, z), stamp, odom_xyt, travel)
        factor = self.graph.add_factor(
            tail, index, z, cv.information_from_covariance(cov, z[2]), FactorKind.ODOMETRY
        )
        self.chain.append(stamp, index, factor)
        self._tail_cov = cv.compound_covariance(tail_map, self._tail_cov, z, cov)
        # Placed at the tail's estimate composed with z: a zero residual, so an
        # optimal estimate stays optimal (Backend.settled).
        self._touch(extension=True)
        return index

    # ====================================================== stamp lookup
    def odom_at(self, stamp: int) -> FloatArray:
        """``(3,)`` odom pose at a stamp: buffer, else a keyframe within tolerance, else NaN."""
        tol_ns = self.config.stamp_tolerance_sec * 1e9
        return backend_stamps.odom_at(self.buffer, self.chain, self._odom_xyt, stamp, tol_ns)

    def locate(self, stamp: int) -> backend_stamps.Location:
        """Resolve a stamp: exact/nearest keyframe, a new interpolated pose, pending or rejected.

        A stamp outside the live chain's span (first keyframe to newest
        odometry, widened by the tolerance) that matches a map pose names it.
        """
        tol_ns = self.config.stamp_tolerance_sec * 1e9
        if len(self.map):
            live = len(self.chain) and (
                self.chain.stamps_ns[0] - tol_ns <= stamp <= self.latest_stamp_ns + tol_ns
            )
            index = None if live else self.map.lookup(stamp, tol_ns)
            if index is not None:
                return backend_stamps.Location("pose", stamp, index=index)
        return backend_stamps.locate(
            stamp,
            chain=self.chain,
            buffer=self.buffer,
            poses_xyt=self.graph.poses_xyt,
            odom_xyt=self._odom_xyt,
            travel=self._travel,
            graph=self.graph,
            latest_stamp_ns=self.latest_stamp_ns,
            tol_ns=self.config.stamp_tolerance_sec * 1e9,
            max_gap_ns=self.config.max_odom_gap_sec * 1e9,
            gap_var_xy=self.config.odom_gap_sigma_xy_m**2,
        )

    def release_gauge(self) -> bool:
        """Weaken the first-pose prior once absolute priors hold the position; True if done now.

        The first keyframe's prior (factor 0) only fixes the gauge; an absolute
        prior with x and y fixes it instead, and a strong first-pose prior would
        pull the map frame towards the odometry origin (see ``prior_axes``).
        """
        graph = self.graph
        if not len(self.chain) or graph.num_factors == 0:
            return False
        if graph.factor_kind[0] != FactorKind.PRIOR or graph.factor_i[0] != self.chain.indices[0]:
            return False
        released = prior_axes.released_gauge_information()
        if np.array_equal(graph.factor_info[0], released):
            return False
        graph.set_factor(0, info=released)
        self._touch()
        return True

    def materialize(self, loc: backend_stamps.Location) -> int:
        """Graph index of a located stamp ("pose" or "new"), inserting the interpolated pose."""
        if loc.kind == "pose":
            return loc.index
        if loc.chain_pos >= len(self.chain):
            # After the newest keyframe but covered by odometry: an early keyframe.
            return self._add_keyframe(loc.stamp_ns, loc.odom_xyt, loc.travel)
        # Between two keyframes: a new pose that splits the odometry factor between them.
        p = self._new_pose(loc.map_xyt, loc.stamp_ns, loc.odom_xyt, loc.travel)
        backend_stamps.split_odometry_factor(
            self.graph, self.chain, self._odom_xyt, self._travel, loc, p
        )
        self._touch()
        return p

    # ================================================================= maps
    def append_map(
        self, loaded: PoseGraph, odom_xyt: FloatArray, travel: FloatArray
    ) -> NDArray[np.int64]:
        """Add a loaded graph as map poses (``(K, 3)`` odom, ``(K, 2)`` travel); new indices."""
        new = maps.append_graph(self.graph, loaded)
        self._reserve(self.graph.num_poses)
        self._odom_xyt[new] = odom_xyt
        self._travel[new] = travel
        self.map.add(new, loaded.stamps_ns)
        self._touch()
        return new

    def freeze_chain(self) -> int:
        """Make every live keyframe but the newest a map pose; how many moved."""
        n = len(self.chain)
        if n <= 1:
            return 0
        self.map.add(self.chain.indices[:-1], self.chain.stamps_ns[:-1])
        self.chain = kf.KeyframeChain.from_arrays(
            self.chain.stamps_ns[-1:], self.chain.indices[-1:], np.array([-1], dtype=np.int64)
        )
        self._touch()
        return n - 1

    def drop_poses(self, keep: NDArray[np.bool_]) -> NDArray[np.int64]:
        """Remove the poses where ``keep`` is False (and their factors); ``new_index[old]``.

        The removed poses must be the oldest entries of the chain (or map poses).
        """
        new_index, factor_kept = self.graph.remove_poses(keep)
        n_old = len(keep)
        for name in ("_odom_xyt", "_travel"):
            arr = getattr(self, name)
            kept = arr[:n_old][keep]
            arr[: len(kept)] = kept
        factor_new = np.where(factor_kept, np.cumsum(factor_kept) - 1, -1)
        chain_keep = keep[self.chain.indices]
        nxt = self.chain.next_factor[chain_keep]
        self.chain = kf.KeyframeChain.from_arrays(
            self.chain.stamps_ns[chain_keep],
            new_index[self.chain.indices[chain_keep]],
            np.where(nxt >= 0, factor_new[np.maximum(nxt, 0)], -1),
        )
        self.map.remap(new_index)
        self._touch()
        return new_index

    # ============================================================= estimate
    def install_estimate(self, num_solved: int, poses_xyt: Any) -> None:
        """Take a solve's ``(num_solved, 3)`` poses; place the poses added since by odometry."""
        poses = self.graph.poses_xyt
        poses[:num_solved] = np.asarray(poses_xyt, dtype=np.float64)
        if self.graph.num_poses > num_solved:
            place_new_poses(self.chain.indices, poses, self._odom_xyt, num_solved)

    def adopt_tail_marginal(self, tail: int, cov_xyt: FloatArray) -> None:
        """Take the ``(3, 3)`` solved marginal of keyframe ``tail`` if it is still the newest.

        Keyframes added during the solve keep their propagated covariance.
        """
        if self.chain.tail_index == tail:
            self._tail_cov = cov_xyt

    # ============================================================== outputs
    def path(
        self, latest: tuple[int, FloatArray, FloatArray] | None = None
    ) -> tuple[NDArray[np.int64], FloatArray]:
        """``(stamps_ns (K,), poses_xyt (K, 3))``: keyframes plus the latest pose, map frame.

        ``latest``: :meth:`latest_pose` when the caller has it already (an estimate
        takes both, computed once); None computes it (None only while the chain is empty).
        """
        if latest is None:
            latest = self.latest_pose()
        return outputs.path(self.chain, self.graph.poses_xyt, latest)

    def latest_odometry(self) -> tuple[int, FloatArray] | None:
        """``(stamp_ns, odom_xyt (3,))`` of the newest accepted odometry, None before any."""
        if self.latest_stamp_ns is None:
            return None
        return self.latest_stamp_ns, self._latest_odom_xyt.copy()

    def latest_pose(self) -> tuple[int, FloatArray, FloatArray] | None:
        """``(stamp_ns, pose_xyt (3,), cov_xyt (3, 3))`` of the newest odometry, None when empty."""
        if not len(self.chain):
            return None
        if int(self.latest_stamp_ns) <= self.chain.tail_stamp_ns:
            open_cov = self._open_cov  # unused: the newest odometry is the newest keyframe
        else:
            tail_travel = self._travel[self.chain.tail_index]
            open_cov = outputs.open_covariance(
                self.config, self._open_cov, self._latest_travel, tail_travel
            )
        return outputs.latest_pose(
            self.chain,
            self.graph.poses_xyt,
            self._odom_xyt,
            self.latest_stamp_ns,
            self._latest_odom_xyt,
            self._tail_cov,
            open_cov,
        )

    def map_to_odom(self) -> FloatArray:
        """``(3,)`` T_map_odom at the newest keyframe (0 when empty)."""
        return outputs.map_to_odom(self.chain, self.graph.poses_xyt, self._odom_xyt)

    def loop_edges(self, rejected_log: RejectedLog) -> LoopEdges:
        """Accepted loop factors and the rejected closures of ``rejected_log``, for markers."""
        return outputs.loop_edges(self.graph, self.chain, self._odom_xyt, rejected_log)

    # =========================================================== persistence
    def state_fields(self) -> dict[str, Any]:
        """The trajectory's keyword arguments of ``persistence.state_to_dict``."""
        n = self.graph.num_poses
        latest = None
        if self.latest_stamp_ns is not None:
            latest = (self.latest_stamp_ns, self._latest_odom_xyt, self._latest_travel)
        return {
            "odom_xyt": self._odom_xyt[:n],
            "travel": self._travel[:n],
            "chain": self.chain,
            "latest": latest,
            "odom_buffer": self.buffer,
            "open_cov": self._open_cov,
            "tail_cov": self._tail_cov,
            "map_indices": self.map.indices,
        }

    def restore(self, graph: PoseGraph, restored: dict[str, Any]) -> None:
        """Take a loaded graph and the checked state of ``persistence.restore_state``.

        Meant for an empty trajectory (the caller resets first).
        """
        self.graph = graph
        n = graph.num_poses
        self._reserve(n)
        self._odom_xyt[:n] = restored["odom_xyt"]
        self._travel[:n] = restored["travel"]
        self.chain = restored["chain"]
        self._open_cov = restored["open_cov"]
        self._tail_cov = restored["tail_cov"]
        latest = restored["latest"]
        if latest is not None:
            self.latest_stamp_ns, self._latest_odom_xyt, self._latest_travel = latest
        self.buffer = restored["odom_buffer"]
        map_indices = restored["map_indices"]
        self.map.add(map_indices, graph.stamps_ns[map_indices])
