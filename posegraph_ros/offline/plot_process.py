"""``trajectory.png`` drawn by a forked child that imports matplotlib while the replay runs.

Importing matplotlib and drawing the picture take about a second at the end
of a replay. :class:`PlotProcess` forks before the replay starts; the child
imports :mod:`posegraph_ros.offline.plot` meanwhile and waits for the arrays
to draw (:class:`PlotData`, picklable), while the parent writes the other
outputs. The picture is the one :func:`plot.plot_trajectories` draws in-process.
"""

from __future__ import annotations

import multiprocessing
import signal
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

import msg_adapters as ma

if TYPE_CHECKING:
    from posegraph_ros.offline.replay_types import ReplayResult

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PlotData:
    """What the picture shows (a replay result's arrays; names as ``ReplayResult``'s).

    Attributes:
        stamps_ns: ``(N,)`` keyframe stamps in stamp order.
        optimized_xyt: ``(N, 3)`` optimized keyframe poses.
        odometry_xyt: ``(N, 3)`` raw odometry at the keyframes.
        gt_stamps_ns: ``(G,)`` ground-truth stamps.
        gt_xyt: ``(G, 3)`` ground-truth poses.
        accepted_xy: ``(A, 2, 2)`` accepted loop-closure segments.
        rejected_xy: ``(R, 2, 2)`` rejected loop-closure segments.
    """

    stamps_ns: NDArray[np.int64]
    optimized_xyt: FloatArray
    odometry_xyt: FloatArray
    gt_stamps_ns: NDArray[np.int64]
    gt_xyt: FloatArray
    accepted_xy: FloatArray
    rejected_xy: FloatArray

    @classmethod
    def of(cls, result: ReplayResult) -> PlotData:
        """The arrays of a replay result (loop edges from its back end)."""
        edges = result.backend.loop_edges()
        return cls(
            stamps_ns=result.stamps_ns,
            optimized_xyt=result.optimized_xyt,
            odometry_xyt=result.odometry_xyt,
            gt_stamps_ns=result.gt_stamps_ns,
            gt_xyt=result.gt_xyt,
            accepted_xy=ma.segments_xy(edges.accepted_xyt_i, edges.accepted_xyt_j),
            rejected_xy=ma.segments_xy(edges.rejected_xyt_i, edges.rejected_xyt_j),
        )


def _serve(conn: Connection) -> None:
    """The child: import matplotlib, then draw the one picture asked for (or none)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it sends None to stop
    try:
        from posegraph_ros.offline import plot

        request = conn.recv()
        if request is None:
            return
        path, data, report = request
        plot.draw_png(path, data, report)
        conn.send(None)
    except EOFError:  # the parent went away
        return
    except Exception as exc:  # the parent raises it
        conn.send(f"{type(exc).__name__}: {exc}")


class PlotProcess:
    """A forked child ready to draw ``trajectory.png``: :meth:`draw`, then :meth:`wait`."""

    def __init__(self) -> None:
        """Fork the child (it starts importing matplotlib at once)."""
        ctx = multiprocessing.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_serve, args=(child,), name="posegraph-replay-plot", daemon=True
        )
        self._process.start()
        child.close()
        self._drawing = False

    def draw(self, path: str | Path, data: PlotData, report: dict[str, Any]) -> None:
        """Start drawing the picture of ``data`` (title numbers from ``report``) into ``path``."""
        self._conn.send((Path(path), data, report))
        self._drawing = True

    def wait(self) -> None:
        """Wait until the picture is written.

        Raises:
            RuntimeError: drawing failed in the child, or the child died.
        """
        try:
            error = self._conn.recv()
        except EOFError:
            error = "the plotting process ended without writing the picture"
        finally:
            self._drawing = False
            self.close()
        if error is not None:
            raise RuntimeError(f"drawing trajectory.png failed: {error}")

    def close(self) -> None:
        """Stop the child without a picture (idempotent)."""
        if self._conn.closed:
            return
        try:
            if not self._drawing:
                self._conn.send(None)
        except OSError:
            pass
        self._conn.close()
        self._process.join(10.0)
