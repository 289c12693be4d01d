"""Shared test set-up: the package importable from a source checkout, the test tiers, and a DDS domain per test.

Tiers (``make test-fast``, ``make test``): a test is in the **fast** (unit) tier unless it carries one of
the markers in :data:`OUTER_TIER` (``ros``: starts DDS participants; ``subprocess``: starts a process, such
as a twin or a CLI run; ``timing``: asserts on wall time, as ratios; ``slow``: over about 0.8 s on the
shared 2-core machine, about 0.3 s quiet, or needs a module fixture that is). The fast tier is ``-m fast``;
the rest is ``-m "not fast"``. A fast test that starts a subprocess fails with a message naming the marker
it lacks, so the tier stays what it says.

Each test runs with a ROS_DOMAIN_ID of its own (:func:`ros_domain`, autouse): a domain in 1..101 no other
test process on this host holds (an exclusive lock file per domain), set in ``os.environ`` for the test
(rclpy and twin subprocesses read it when they start) and restored after.
"""

from __future__ import annotations

import fcntl
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MPLBACKEND", "Agg")

#: markers that put a test outside the fast tier
OUTER_TIER = ("ros", "subprocess", "timing", "slow")
DOMAIN_LOCKS = Path(tempfile.gettempdir()) / "vbi_twin_test_domains"
N_DOMAINS = 101          # ROS_DOMAIN_ID 1..101: the ids whose DDS ports are safe on Linux


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "fast: the unit tier (set by conftest: no marker of OUTER_TIER)")


_MODULE_OUTER = re.compile(r"^pytestmark\s*=.*\bmark\.(" + "|".join(OUTER_TIER) + r")\b", re.M)


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """``-m fast`` does not import a module whose every test is outside the fast tier (a module-level mark):
    the ROS modules' rclpy and node imports cost seconds of a one-minute tier."""
    if config.getoption("markexpr") != "fast" or not collection_path.name.startswith("test_"):
        return None
    try:
        text = collection_path.read_text(encoding="utf-8")
    except OSError:
        return None
    return True if _MODULE_OUTER.search(text) else None


@pytest.hookimpl(tryfirst=True)      # before -m deselects by marker
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if not any(item.get_closest_marker(name) for name in OUTER_TIER):
            item.add_marker(pytest.mark.fast)


@pytest.fixture(autouse=True)
def _fast_tests_start_no_process(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """In the fast tier, starting a subprocess is an error that names the missing marker."""
    if request.node.get_closest_marker("fast") is None:
        return

    def refuse(self, args, *rest, **kwargs):
        raise AssertionError(f"a fast test started a subprocess ({args!r:.80}): mark it pytest.mark.subprocess")

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)


class _DomainLease:
    """An exclusive hold on one ROS_DOMAIN_ID on this host (a locked file), released on close."""

    def __init__(self) -> None:
        DOMAIN_LOCKS.mkdir(parents=True, exist_ok=True)
        start = (os.getpid() * 7) % N_DOMAINS
        for i in range(N_DOMAINS):
            domain = (start + i) % N_DOMAINS + 1
            fd = os.open(DOMAIN_LOCKS / f"{domain}.lock", os.O_CREAT | os.O_RDWR, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            self.domain, self._fd = domain, fd
            return
        raise RuntimeError(f"every ROS_DOMAIN_ID 1..{N_DOMAINS} is held by another test process")

    def close(self) -> None:
        os.close(self._fd)        # closing the descriptor releases the lock


@pytest.fixture(autouse=True)
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """This test's ROS_DOMAIN_ID (held by no other test process on the host), also in ``os.environ``."""
    lease = _DomainLease()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(lease.domain))
    try:
        yield lease.domain
    finally:
        lease.close()
