"""``trajectory.png`` drawn by a child process that imports matplotlib while the replay runs.

Importing matplotlib and drawing the picture take about a second at the end
of a replay. :class:`PlotProcess` starts it before the replay; the child
imports :mod:`posegraph_ros.offline.plot` meanwhile and waits for the arrays
to draw (a picklable ``plot_data.PlotData``), while the parent writes the
other outputs. The picture is the one :func:`plot.plot_trajectories` draws in-process.
"""

from __future__ import annotations

import multiprocessing
import signal
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from posegraph_ros.offline.plot_data import PlotData


def _serve(conn: Connection, parent_end: Connection) -> None:
    """The child: import matplotlib, then draw the one picture asked for (or none)."""
    parent_end.close()  # handed over: closed, a parent that dies is an end of file here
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
    """A child process ready to draw ``trajectory.png``: :meth:`draw`, then :meth:`wait`."""

    def __init__(self) -> None:
        """Start the child (it starts importing matplotlib at once)."""
        # spawn, not fork: a forked child of a process with other threads segfaulted
        # importing matplotlib (in the test suite); a spawned one imports it from scratch.
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(
            target=_serve, args=(child, self._conn), name="posegraph-replay-plot", daemon=True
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
