"""Our schema text is what an independent decoder needs: write CDR to MCAP, decode it back."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message

from hrmr_msgs_py.convert import NS_PER_S, from_msg, to_msg
from hrmr_msgs_py.samples import MESSAGE_TYPES, message_class, sample_data
from hrmr_msgs_py.schemas import schema_name, schema_text


def assert_decoded_equals(expected: dict, decoded, where: str) -> None:
    for name, value in expected.items():
        if name == "stamp_ns":
            stamp = decoded.header.stamp
            assert stamp.sec * NS_PER_S + stamp.nanosec == value, where
            assert decoded.header.frame_id == "world", where
        elif isinstance(value, dict):
            assert_decoded_equals(value, getattr(decoded, name), f"{where}.{name}")
        elif isinstance(value, np.ndarray):
            raw = getattr(decoded, name)
            if isinstance(raw, bytes | bytearray):  # uint8[] decodes as bytes
                got = np.frombuffer(raw, np.uint8)
            else:
                got = np.asarray(list(raw), dtype=value.dtype)
            assert np.array_equal(got, value.ravel()), f"{where}.{name}"
        else:
            assert getattr(decoded, name) == value, f"{where}.{name}"


@pytest.mark.parametrize("name", MESSAGE_TYPES)
def test_schema_decodes_our_cdr(name: str, tmp_path: Path) -> None:
    msg_class = message_class(name)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    msg = to_msg(msg_class, sample_data(msg_class, rng, rows=3))
    path = tmp_path / f"{name}.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="hrmr-navi test")
        schema_id = writer.register_schema(
            name=schema_name(msg_class), encoding="ros2msg",
            data=schema_text(schema_name(msg_class)).encode(),
        )
        channel_id = writer.register_channel(
            topic=f"/test/{name}", message_encoding="cdr", schema_id=schema_id
        )
        writer.add_message(
            channel_id=channel_id, log_time=1, publish_time=1, data=serialize_message(msg)
        )
        writer.finish()
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = [m for _, _, _, m in reader.iter_decoded_messages()]
    assert len(decoded) == 1
    assert_decoded_equals(from_msg(msg), decoded[0], name)


def test_schema_lists_dependencies_once() -> None:
    text = schema_text("hrmr_msgs/msg/Transition")
    assert text.count("MSG: std_msgs/Header") == 1
    assert text.count("MSG: builtin_interfaces/Time") == 1
    assert "MSG: hrmr_msgs/Observation" in text and "MSG: hrmr_msgs/RobotState" in text
    assert text.count("MSG: hrmr_msgs/Auth") == 1  # in Transition and in its Observation
    assert text.count("=" * 80) == 5
