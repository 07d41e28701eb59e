"""Shared fixtures: every test that touches DDS gets its own ROS domain and stays on localhost."""

from __future__ import annotations

import itertools
import os

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
_domains = itertools.count()


def _domain_for_this_run() -> int:
    """Spread pytest sessions (pid) and tests within one session (counter) over 1..100, and
    skip a domain that a participant on this machine uses now (another session's test or run,
    `hrmr run`): a shared domain mixes their topics and slows both sides' discovery. Under
    pytest-xdist each worker keeps to its own residue class, so that two tests starting at the
    same moment on two workers cannot both find a domain free and take it."""
    from hrmr_nodes.domains import domain_in_use

    lanes = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    lane = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0) % lanes
    for _ in range(200):
        domain = 1 + (os.getpid() * 13 + next(_domains) * 7) % 100
        if (domain - 1) % lanes == lane and not domain_in_use(domain):
            return domain
    raise RuntimeError("every ROS domain 1..100 of this test worker is in use on this machine")


def _expected_minutes(item: pytest.Item) -> float:
    slow = item.get_closest_marker("slow")
    return -1.0 if slow is None else float(slow.kwargs.get("minutes", 0.0))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow end-to-end tests first, longest (`@pytest.mark.slow(minutes=...)`) first, so
    that pytest-xdist's workers end together instead of one of them starting a ten-minute
    test when the others are done. A stable sort: the same order in every worker, which
    xdist requires."""
    items.sort(key=lambda item: -_expected_minutes(item))


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS_DOMAIN_ID of its own for this test, exported to the processes it starts."""
    domain = _domain_for_this_run()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain
