"""The replay's output bag written by a child process, so encoding it overlaps the solves.

Writing what the node would publish (a Path and the graph markers after every
solve: about 1 GB of CDR for the M3500 bag, zstd-compressed) costs about as
much as the solves themselves. :class:`OutputBagProcess` has the interface of
:class:`~posegraph_ros.offline.replay_outputs.OutputBag` but only pickles each
call's arguments (the diagnostics' values, the estimate with its Path as the
rows that changed since the last one: :func:`path_delta`) into a pipe;
a child process runs the same ``OutputBag`` on them in the same order, so the
bag holds the same messages at the same log times. Closures echoed as
received are serialized here (their message objects need not pickle).

A failure in the child (a full disk) is raised by :meth:`OutputBagProcess.close`
(or by the call that finds the child gone), as the in-process writer's would be.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import signal
import traceback
from collections.abc import Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend.config import Config
from posegraph_ros.backend.outputs import Estimate
from posegraph_ros.backend.status import LoopEdges, LoopEvent
from posegraph_ros.offline import replay_outputs
from posegraph_ros.offline.replay_outputs import OutputBag

# Calls are sent in batches: one pickle and one pipe write per batch.
_BATCH_CALLS = 16
# Pipe buffer asked for (Linux's default limit, /proc/sys/fs/pipe-max-size).
_PIPE_BYTES = 2**20
# Wait this long for the child to finish the bag after the last call (s).
_CLOSE_TIMEOUT_S = 600.0


class OutputBagError(OSError):
    """The child writing the output bag failed or died."""


class PathDelta(NamedTuple):
    """A Path as a change of the previous one: about 15 % of an M3500 Path's rows move per publish.

    The arrays travel as raw bytes (a numpy array costs more to pickle than its data).

    Attributes:
        keep: leading rows whose stamps are the previous Path's.
        rows: int64 indices below ``keep`` whose pose changed (bitwise).
        row_xyt: float64 ``(K, 3)`` their new poses.
        tail_stamps_ns: int64 stamps from ``keep`` on.
        tail_xyt: float64 ``(M, 3)`` their poses.
    """

    keep: int
    rows: bytes
    row_xyt: bytes
    tail_stamps_ns: bytes
    tail_xyt: bytes


def path_delta(
    old_stamps_ns: NDArray[np.int64],
    old_xyt: NDArray[np.float64],
    stamps_ns: NDArray[np.int64],
    xyt: NDArray[np.float64],
) -> PathDelta:
    """What turns the Path ``(old_stamps_ns, old_xyt)`` into ``(stamps_ns, xyt)``.

    Poses are compared as bits (``-0.0`` is not ``0.0``, a NaN is sent), so
    :func:`apply_path_delta` gives back exactly ``(stamps_ns, xyt)``.
    """
    k = min(len(old_stamps_ns), len(stamps_ns))
    if np.array_equal(old_stamps_ns[:k], stamps_ns[:k]):  # the common case: appended only
        keep = k
    else:
        keep = int(np.flatnonzero(old_stamps_ns[:k] != stamps_ns[:k])[0])
    new = np.ascontiguousarray(xyt, dtype=np.float64)
    old = np.ascontiguousarray(old_xyt[:keep], dtype=np.float64)
    differs = old.view(np.int64) != new[:keep].view(np.int64)
    rows = np.flatnonzero(differs[:, 0] | differs[:, 1] | differs[:, 2])
    tail_stamps = np.ascontiguousarray(stamps_ns[keep:], dtype=np.int64)
    return PathDelta(
        keep,
        rows.astype(np.int64).tobytes(),
        new[rows].tobytes(),
        tail_stamps.tobytes(),
        new[keep:].tobytes(),
    )


def apply_path_delta(
    old_stamps_ns: NDArray[np.int64], old_xyt: NDArray[np.float64], delta: PathDelta
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The Path :func:`path_delta` described: ``(stamps_ns (N,), xyt (N, 3))``."""
    keep = delta.keep
    tail_stamps = np.frombuffer(delta.tail_stamps_ns, np.int64)
    stamps = np.concatenate([old_stamps_ns[:keep], tail_stamps]).astype(np.int64)
    xyt = np.empty((keep + len(tail_stamps), 3))
    xyt[:keep] = old_xyt[:keep]
    xyt[np.frombuffer(delta.rows, np.int64)] = np.frombuffer(delta.row_xyt).reshape(-1, 3)
    xyt[keep:] = np.frombuffer(delta.tail_xyt).reshape(-1, 3)
    return stamps, xyt


def _pack_pose(latest: Any, map_to_odom_xyt: Any) -> tuple[int | None, bytes]:
    """An estimate's latest pose and map->odom as ``(stamp or None, 15 float64 as bytes)``."""
    if latest is None:
        return None, np.asarray(map_to_odom_xyt, dtype=np.float64).tobytes()
    numbers = np.concatenate([np.ravel(latest[1]), np.ravel(latest[2]), np.ravel(map_to_odom_xyt)])
    return int(latest[0]), numbers.astype(np.float64).tobytes()


def _unpack_pose(stamp_ns: int | None, data: bytes) -> tuple[Any, NDArray[np.float64]]:
    """``(latest, map_to_odom_xyt)`` of :func:`_pack_pose`."""
    numbers = np.frombuffer(data, np.float64)
    if stamp_ns is None:
        return None, numbers
    return (stamp_ns, numbers[:3], numbers[3:12].reshape(3, 3)), numbers[12:]


class _Receiver:
    """The child's side: rebuilds each estimate from its Path delta, runs the OutputBag."""

    def __init__(self, out: OutputBag) -> None:
        self.out = out
        self._stamps = np.zeros(0, np.int64)
        self._xyt = np.zeros((0, 3))
        self._last: Estimate | None = None

    def estimate_delta(
        self, version: int, delta: PathDelta, stamp_ns: int | None, numbers: bytes, now_ns: int
    ) -> None:
        self._stamps, self._xyt = apply_path_delta(self._stamps, self._xyt, delta)
        latest, map_to_odom_xyt = _unpack_pose(stamp_ns, numbers)
        self._last = Estimate(version, self._stamps, self._xyt, latest, map_to_odom_xyt)
        self.out.publish_estimate(self._last, now_ns)

    def markers_of_last(self, loop_edges: LoopEdges, now_ns: int) -> None:
        assert self._last is not None
        self.out.publish_markers(dataclasses.replace(self._last, loop_edges=loop_edges), now_ns)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.out, name)


def _serve(
    conn: Connection,
    reply: Connection,
    parent_ends: tuple[Connection, ...],
    path: Path,
    config: Config,
    markers: bool,
) -> None:
    """The child: open the bag, run every batch of calls in order, close, report the counts."""
    # The parent's ends are handed over too: closed, so a parent that dies
    # without closing is an end of file here, not a child waiting for ever.
    for end in parent_ends:
        end.close()
    # Ctrl-C goes to the whole process group: the parent stops the replay and
    # closes the bag through the pipe, so what was written stays readable.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    error = None
    out: OutputBag | None = None
    try:
        out = OutputBag(path, config, markers=markers).__enter__()
        receiver = _Receiver(out)
        while (batch := conn.recv()) is not None:
            for name, args in batch:
                getattr(receiver, name)(*args)
    except BaseException as exc:  # reported to the parent, which raises it
        error = f"{type(exc).__name__}: {exc}"
        traceback.print_exc()
        # Keep reading until the parent closes, so its sends do not block.
        try:
            while conn.recv() is not None:
                pass
        except EOFError:
            pass
    finally:
        try:
            if out is not None:
                out.close()
        except BaseException as exc:
            error = error or f"{type(exc).__name__}: {exc}"
    reply.send((error, dict(out.counts) if out is not None else {}))
    reply.close()


def _enlarge_pipe(fd: int) -> None:
    """Give a pipe a 1 MiB buffer where Linux allows it: fewer blocking writes per batch."""
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), _PIPE_BYTES)
    except (ImportError, OSError):
        pass  # the default buffer works, with more context switches


class OutputBagProcess:
    """:class:`OutputBag` in a child process; open with ``with OutputBagProcess(...) as out:``.

    Attributes:
        counts: messages written per topic (known after :meth:`close`).
    """

    def __init__(self, path: str | Path, config: Config, *, markers: bool = True) -> None:
        """Prepare the bag (the directory must not exist); see :class:`OutputBag`."""
        self.path = Path(path)
        self._config = config
        self._markers = markers
        self.counts: dict[str, int] = {}
        self._batch: list[tuple[str, tuple[Any, ...]]] = []
        # The Path the child has (sent as deltas) and the estimate it belongs to.
        self._sent_stamps = np.zeros(0, np.int64)
        self._sent_xyt = np.zeros((0, 3))
        self._last_estimate: Estimate | None = None
        self._conn: Connection | None = None
        self._reply: Connection | None = None
        self._process: multiprocessing.process.BaseProcess | None = None

    def __enter__(self) -> OutputBagProcess:
        # spawn, not fork: a fork of a process with other threads (DDS, BLAS, a test run's)
        # can deadlock or crash in the child (a forked child segfaulted importing matplotlib in
        # the test suite); the child imports what it needs while the replay starts.
        ctx = multiprocessing.get_context("spawn")
        # One-way pipes (calls down, the result up): a pipe's buffer can be enlarged.
        calls_in, calls_out = ctx.Pipe(duplex=False)
        reply_in, reply_out = ctx.Pipe(duplex=False)
        _enlarge_pipe(calls_out.fileno())
        self._process = ctx.Process(
            target=_serve,
            args=(
                calls_in,
                reply_out,
                (calls_out, reply_in),
                self.path,
                self._config,
                self._markers,
            ),
            name="posegraph-replay-output-bag",
            daemon=True,
        )
        self._process.start()
        calls_in.close()
        reply_out.close()
        self._conn, self._reply = calls_out, reply_in
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Send what is left, wait for the child to finish the bag (idempotent).

        Raises:
            OutputBagError: the child failed (the bag may be incomplete).
        """
        conn, self._conn = self._conn, None
        if conn is None:
            return
        reply = self._reply
        assert reply is not None and self._process is not None
        try:
            self._flush(conn)
            conn.send(None)
            if not reply.poll(_CLOSE_TIMEOUT_S):
                raise OutputBagError(f"the output bag {self.path} was not finished in time")
            error, self.counts = reply.recv()
        except (EOFError, OSError) as exc:
            raise OutputBagError(f"writing the output bag {self.path} failed: {exc}") from exc
        finally:
            conn.close()
            reply.close()
            self._process.join(5.0)
        if error is not None:
            raise OutputBagError(f"writing the output bag {self.path} failed: {error}")

    # ------------------------------------------------------------ calls
    def _call(self, name: str, *args: Any) -> None:
        self._batch.append((name, args))
        if len(self._batch) >= _BATCH_CALLS:
            conn = self._conn
            if conn is None:
                raise OutputBagError(f"the output bag {self.path} is closed")
            self._flush(conn)

    def _flush(self, conn: Connection) -> None:
        if self._batch:
            batch, self._batch = self._batch, []
            try:
                conn.send(batch)
            except OSError as exc:  # the child died: its report, if any, comes at close
                raise OutputBagError(f"writing the output bag {self.path} failed: {exc}") from exc

    def publish_estimate(self, estimate: Estimate, now_ns: int) -> None:
        """Path, latest pose and map->odom (see :meth:`OutputBag.publish_estimate`)."""
        stamps, xyt = estimate.path_stamps_ns, estimate.path_xyt
        delta = path_delta(self._sent_stamps, self._sent_xyt, stamps, xyt)
        self._sent_stamps, self._sent_xyt = stamps, xyt
        self._last_estimate = estimate
        pose = _pack_pose(estimate.latest, estimate.map_to_odom_xyt)
        self._call("estimate_delta", estimate.version, delta, *pose, now_ns)

    def path_pending(self, version: int) -> bool:
        """Never: every estimate is written with its Path."""
        return False

    def publish_empty_path(self, now_ns: int) -> None:
        """An empty Path (after a reset), so viewers drop the old trajectory."""
        self._call("publish_empty_path", now_ns)

    def wants_markers(self) -> bool:
        """True unless the bag was opened with ``markers=False``."""
        return self._markers

    def publish_markers(self, estimate: Estimate, now_ns: int) -> None:
        """Graph markers (see :meth:`OutputBag.publish_markers`)."""
        if not self._markers or estimate.loop_edges is None:
            return
        if estimate is self._last_estimate:  # after a solve: the Path the child has
            self._call("markers_of_last", estimate.loop_edges, now_ns)
        else:
            self._call("publish_markers", estimate, now_ns)

    def publish_diagnostics(self, values: Mapping[str, Any], now_ns: int) -> None:
        """One DiagnosticStatus of the values (see :meth:`OutputBag.publish_diagnostics`)."""
        self._call("publish_diagnostics", values, now_ns)

    def publish_loop_events(self, events: list[LoopEvent], now_ns: int) -> None:
        """Echo decided loop closures as ``LoopClosureDecision`` (priors are only counted)."""
        self._call("publish_loop_events", events, now_ns)

    def echo_rejected(self, msg: Any, now_ns: int, reason: str) -> None:
        """Echo a closure the adapters refused, serialized here (the message may not pickle)."""
        topic, data = replay_outputs.rejected_echo(msg, reason)
        self._call("write_raw_message", topic, now_ns, data)
