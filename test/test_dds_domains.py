"""The DDS domain ids of the tests: valid, and never shared between two test runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import rclpy_helpers
from rclpy_helpers import DOMAIN_BLOCKS, next_domain_id

TEST_DIR = Path(__file__).resolve().parent
# Fast DDS (RTPS) ports of domain d, participant p: 7400 + 250 d + {0, 1} (multicast),
# + 10 + 2 p and + 11 + 2 p (unicast). Linux's default ephemeral range, where the
# kernel hands out ports to anyone, is 32768-60999.
EPHEMERAL = range(32768, 61000)
PARTICIPANTS = 30  # more than any test starts in one domain


def _ports(domain: int) -> list[int]:
    base = 7400 + 250 * domain
    return [base, base + 1, *(base + 10 + 2 * p + u for p in range(PARTICIPANTS) for u in (0, 1))]


def test_domain_blocks_are_valid_and_disjoint() -> None:
    ids = [d for block in DOMAIN_BLOCKS for d in block]
    assert len(ids) == len(set(ids))
    assert 0 not in ids  # everyone's default domain
    assert all(1 <= d <= 101 or 215 <= d <= 232 for d in ids)
    for d in ids:
        assert all(p <= 65535 and p not in EPHEMERAL for p in _ports(d)), d


def test_consecutive_tests_get_different_ids_of_one_block() -> None:
    block = rclpy_helpers._lease_domain_block()
    ids = [next_domain_id() for _ in range(len(block))]
    assert sorted(ids) == list(block)


def test_another_test_run_leases_another_block() -> None:
    mine = rclpy_helpers._lease_domain_block()
    code = "import rclpy_helpers as h; b = h._lease_domain_block(); print(b.start, b.stop)"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=TEST_DIR, capture_output=True, text=True, check=True
    ).stdout.split()
    theirs = range(int(out[0]), int(out[1]))
    assert not set(theirs) & set(mine)


def test_a_benchmark_leases_an_id_outside_the_test_runs_block() -> None:
    # bench_node and bench_soak take their ids from DomainIds: leased from the same blocks.
    mine = rclpy_helpers._lease_domain_block()
    code = (
        "from posegraph_ros.ros.dds_domains import DomainIds as D; d = D(); "
        "print(d.next(), d.next())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    ids = [int(v) for v in out]
    assert ids[0] != ids[1]  # successive contexts of one run: ids in turn
    assert not set(ids) & set(mine)
    assert all(any(d in block for block in DOMAIN_BLOCKS) for d in ids)


def test_a_requested_domain_id_is_kept_and_checked() -> None:
    from posegraph_ros.ros.dds_domains import DomainIds

    fixed = DomainIds(42)
    assert [fixed.next(), fixed.next()] == [42, 42]
    for bad in (-1, 102, 214, 233):
        with pytest.raises(ValueError, match="0-101 or 215-232"):
            DomainIds(bad)
