"""numpy <-> message conversion: exact round trips for every type, and clear errors."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from hrmr_msgs_py.convert import MessageError, from_msg, to_msg
from hrmr_msgs_py.samples import MESSAGE_TYPES, message_class, sample_data


def assert_same(expected, actual, where: str = "") -> None:
    if isinstance(expected, dict):
        assert set(expected) == set(actual), where
        for key in expected:
            assert_same(expected[key], actual[key], f"{where}.{key}")
    elif isinstance(expected, np.ndarray):
        actual = np.asarray(actual)
        assert actual.shape == expected.shape, where
        np.testing.assert_array_equal(actual, expected.astype(actual.dtype), err_msg=where)
        # exact: the values survive the cast to the wire type unchanged
        assert np.array_equal(actual.astype(expected.dtype), expected), where
    else:
        assert expected == actual, where


@pytest.mark.parametrize("name", MESSAGE_TYPES)
@pytest.mark.parametrize("rows", [0, 1, 5])
def test_round_trip_exact(name: str, rows: int) -> None:
    rng = np.random.default_rng(zlib.crc32(f"{name}/{rows}".encode()))
    data = sample_data(message_class(name), rng, rows=rows)
    assert_same(data, from_msg(to_msg(message_class(name), data)), name)


def _comm(**overrides):
    data = dict(
        stamp_ns=0, sender_id=1, episode=0, step=0, hop=0,
        sender_position=np.zeros(2), query=np.zeros(128), key=np.zeros(128), value=np.zeros(128),
    )
    data.update(overrides)
    return data


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"query": np.full(128, np.nan)}, r"CommMessage\.query: non-finite"),
        ({"sender_position": np.array([0.0, np.inf])}, r"sender_position: non-finite"),
        ({"sender_position": np.zeros(3)}, r"sender_position: expected 2 values"),
        ({"key": np.zeros(64)}, r"must have the same length: query=128, key=64, value=128"),
        ({"query": np.zeros((2, 64))}, r"query: expected a 1-D array"),
        ({"sender_id": -1}, r"sender_id: -1 out of range"),
        ({"hop": 300}, r"hop: 300 out of range"),
        ({"step": 1.5}, r"step: expected an integer"),
        ({"stamp_ns": -5}, r"negative simulation time"),
        ({"velocity": np.zeros(2)}, r"unknown field\(s\) \['velocity'\]"),
    ],
)
def test_to_msg_rejects_bad_data(overrides, message) -> None:
    from hrmr_msgs.msg import CommMessage

    with pytest.raises(MessageError, match=message):
        to_msg(CommMessage, _comm(**overrides))


def test_missing_field_is_named() -> None:
    from hrmr_msgs.msg import CommMessage

    data = _comm()
    del data["value"]
    with pytest.raises(MessageError, match=r"CommMessage\.value: missing"):
        to_msg(CommMessage, data)


def test_matrix_shape_and_row_groups_checked() -> None:
    Observation = message_class("Observation")
    data = sample_data(Observation, np.random.default_rng(0), rows=3)
    bad = dict(data, robot_states=np.zeros((3, 5)))
    with pytest.raises(MessageError, match=r"robot_states: expected shape \(n, 6\)"):
        to_msg(Observation, bad)
    bad = dict(data, robot_ids=np.arange(2))
    with pytest.raises(MessageError, match=r"robot_ids=2, robot_states=3"):
        to_msg(Observation, bad)


def test_from_msg_rejects_malformed_wire_messages() -> None:
    """Messages from the network bypass to_msg; from_msg must catch what a bad sender sent."""
    Observation = message_class("Observation")
    msg = to_msg(Observation, sample_data(Observation, np.random.default_rng(1), rows=2))
    msg.robot_states.append(0.0)  # 13 values: not a whole number of rows of 6
    with pytest.raises(MessageError, match="not a whole number of rows of 6"):
        from_msg(msg)
    msg = to_msg(Observation, sample_data(Observation, np.random.default_rng(1), rows=2))
    msg.obstacle_states[3] = float("inf")
    with pytest.raises(MessageError, match=r"obstacle_states: non-finite"):
        from_msg(msg)
    msg = to_msg(Observation, sample_data(Observation, np.random.default_rng(1), rows=2))
    msg.ego.heading = float("nan")
    with pytest.raises(MessageError, match=r"RobotState\.heading: non-finite"):
        from_msg(msg)
    Comm = message_class("CommMessage")
    msg = to_msg(Comm, _comm())
    msg.value = msg.value[:100]
    with pytest.raises(MessageError, match="query=128, key=128, value=100"):
        from_msg(msg)


def test_throttled_warnings_fold_repeats_into_a_count():
    from hrmr_msgs_py.throttle import ThrottledWarnings

    now = [0.0]
    lines: list[str] = []
    warn = ThrottledWarnings(lines.append, interval_s=1.0, clock=lambda: now[0])
    for _ in range(500):
        warn.warn("held", "robot 1 held")
        now[0] += 0.01  # 100 a second, for 5 s
    warn.warn("other", "another reason gets its own line")
    assert len(lines) == 6
    assert lines[0] == "robot 1 held"
    assert lines[1].startswith("robot 1 held (and 99 more like it")
    assert lines[-1] == "another reason gets its own line"


def test_comm_routing_read_from_the_bytes_matches_the_message():
    """Robots drop most of /comm on these four fields before deserialising: they must be
    the message's own, and anything laid out otherwise must fall back (None)."""
    from hrmr_msgs.msg import CommMessage
    from rclpy.serialization import serialize_message

    from hrmr_msgs_py.peek import comm_routing

    rng = np.random.default_rng(3)
    for _ in range(50):
        data = sample_data(CommMessage, rng, rows=int(rng.integers(0, 9)))
        data.pop("auth")
        data.update(sender_id=int(rng.integers(0, 2**32)), episode=int(rng.integers(0, 2**32)),
                    step=int(rng.integers(0, 2**32)), hop=int(rng.integers(0, 256)))
        wire = serialize_message(to_msg(CommMessage, data))
        assert comm_routing(wire) == (data["sender_id"], data["episode"], data["step"],
                                      data["hop"])
    odd = to_msg(CommMessage, data)
    odd.header.frame_id = "map"
    assert comm_routing(serialize_message(odd)) is None
    assert comm_routing(b"\x00\x00" + wire[2:]) is None  # big-endian CDR: not read here
    assert comm_routing(wire[:20]) is None
