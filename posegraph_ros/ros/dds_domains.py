"""DDS domain ids leased per process, so concurrent runs on one machine never share one.

Valid ids for ROS 2 with Fast DDS on Linux are 0-101 and 215-232 (the ports of
the others, 7400 + 250 * id + ..., fall in the ephemeral range 32768-60999;
above 232 they pass 65535); 0 is everyone's default and is left alone. The
ids are cut into blocks; a process leases one block for its lifetime by an
``flock`` on one file per block in the temp directory (the kernel releases it
when the process ends, also on SIGKILL). The test suite and the DDS benchmarks
(``bench_node``, ``bench_soak``) lease from the same blocks, so a benchmark and a
test run, or two benchmarks, never cross-talk. Within a process, consecutive
users draw the block's ids in turn (``next_domain_id``): a participant of a
context just shut down can linger until its lease runs out.

No rclpy here: only ids, files and locks.
"""

from __future__ import annotations

import fcntl
import itertools
import os
import tempfile
import warnings
from pathlib import Path

DOMAIN_BLOCK_SIZE = 8
DOMAIN_BLOCKS: tuple[range, ...] = (
    *(range(start, start + DOMAIN_BLOCK_SIZE) for start in range(1, 97, DOMAIN_BLOCK_SIZE)),
    range(215, 223),
    range(223, 231),
)
LOCK_DIR = Path(tempfile.gettempdir()) / "posegraph_ros-dds-domains"
_leased: tuple[range, int] | None = None  # (block, fd holding its lock; -1: none)
_domain_turn = itertools.count()


def lease_domain_block() -> range:
    """This process's block of domain ids (leased on first use, held until exit).

    When every block is leased elsewhere, warns and shares one (the run still
    works, but may see another run's traffic).
    """
    global _leased
    if _leased is not None:
        return _leased[0]
    LOCK_DIR.mkdir(mode=0o777, exist_ok=True)
    first = os.getpid() % len(DOMAIN_BLOCKS)  # spread the search start between processes
    for k in range(len(DOMAIN_BLOCKS)):
        block = DOMAIN_BLOCKS[(first + k) % len(DOMAIN_BLOCKS)]
        try:
            fd = os.open(LOCK_DIR / f"domains-{block.start}.lock", os.O_RDONLY | os.O_CREAT, 0o666)
        except OSError:
            continue  # another user's file we cannot open: treat as taken
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _leased = (block, fd)
        return block
    block = DOMAIN_BLOCKS[first]
    warnings.warn(
        f"all {len(DOMAIN_BLOCKS)} DDS domain blocks are leased by other runs; "
        f"sharing ids {block.start}-{block.stop - 1}",
        stacklevel=2,
    )
    _leased = (block, -1)
    return block


def lease_fd() -> int | None:
    """The descriptor holding this process's lease (None: none leased, or sharing a block).

    A child process given it (``pass_fds``) keeps the block taken for as long as
    it lives, even should it outlive this process.
    """
    return _leased[1] if _leased is not None and _leased[1] >= 0 else None


def next_domain_id() -> int:
    """A domain id of this process's leased block, the next one in turn."""
    block = lease_domain_block()
    return block[next(_domain_turn) % len(block)]


VALID_DOMAIN_IDS = (range(0, 102), range(215, 233))


class DomainIds:
    """Domain ids for a run's successive contexts: a fixed one, or this process's lease."""

    def __init__(self, requested: int | None = None) -> None:
        """``requested``: the id every context gets (a ``--domain-id`` option); None: leased.

        Raises:
            ValueError: ``requested`` is not a valid Fast DDS domain id (0-101, 215-232).
        """
        if requested is not None and not any(requested in r for r in VALID_DOMAIN_IDS):
            raise ValueError(
                f"DDS domain id {requested} is not valid with Fast DDS on Linux: use 0-101 or "
                "215-232 (or leave it out to lease a free one)"
            )
        self.requested = requested

    def next(self) -> int:
        """The id for the next context."""
        return self.requested if self.requested is not None else next_domain_id()
