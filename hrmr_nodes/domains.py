"""Choosing an isolated ROS domain for a run, and the environment its processes get."""

from __future__ import annotations

import os
import random
import socket

# RTPS well-known ports (DDS spec 9.6.1.1): PB=7400, DG=250, PG=2, d1=10 (unicast metatraffic
# of participant i: PB + DG*domain + d1 + PG*i).  A domain where one of the first participants'
# ports is bound is in use on this machine (participant 0 may have left while others stay).
_PORT_BASE, _DOMAIN_GAIN, _PARTICIPANT_GAIN, _UNICAST_OFFSET = 7400, 250, 2, 10
_PARTICIPANTS_CHECKED = 12
MAX_DOMAIN_ID = 101  # the highest domain whose ports stay below the Linux ephemeral range


def domain_in_use(domain_id: int) -> bool:
    for participant in range(_PARTICIPANTS_CHECKED):
        port = (_PORT_BASE + _DOMAIN_GAIN * domain_id + _UNICAST_OFFSET
                + _PARTICIPANT_GAIN * participant)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("0.0.0.0", port))
            except OSError:
                return True
    return False


def pick_domain_id(rng: random.Random | None = None) -> int:
    """A domain in 1..101 that no participant on this machine uses now."""
    rng = rng or random.Random()
    candidates = list(range(1, MAX_DOMAIN_ID + 1))
    rng.shuffle(candidates)
    for domain_id in candidates:
        if not domain_in_use(domain_id):
            return domain_id
    raise RuntimeError("every ROS domain 1..101 is in use on this machine")


def ros_environment(domain_id: int) -> dict[str, str]:
    """os.environ for a child process on `domain_id`, discovery kept on this machine."""
    if not 0 <= domain_id <= 232:
        raise ValueError(f"ROS domain id must be in 0..232, got {domain_id}")
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
    env["PYTHONUNBUFFERED"] = "1"
    return env
