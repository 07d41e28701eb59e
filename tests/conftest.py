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
    `hrmr run`): a shared domain mixes their topics and slows both sides' discovery."""
    from hrmr_nodes.domains import domain_in_use

    for _ in range(100):
        domain = 1 + (os.getpid() * 13 + next(_domains) * 7) % 100
        if not domain_in_use(domain):
            return domain
    raise RuntimeError("every ROS domain 1..100 is in use on this machine")


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS_DOMAIN_ID of its own for this test, exported to the processes it starts."""
    domain = _domain_for_this_run()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain
