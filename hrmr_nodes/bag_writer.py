"""An MCAP writer for ROS 2 bags: profile ros2, ros2msg schemas with dependencies, CDR payloads.

Messages go in already serialised (CDR bytes straight from a raw subscription), so recording
costs no decode/encode.  The file is flushed chunk by chunk (at least every `flush_every_s`):
MCAP chunks carry their own CRC, so a recorder that is killed leaves a file that readers
decode up to its last flushed chunk.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from hrmr_msgs_py.schemas import schema_text

LIBRARY = "hrmr-navi recorder"


class BagWriter:
    """Write CDR messages of named ROS types to one MCAP file."""

    def __init__(self, path: Path, flush_every_s: float = 0.25, chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: BinaryIO = self.path.open("wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.messages_written = 0
        self._closed = False

    def add_channel(self, topic: str, type_name: str, qos_yaml: str = "") -> None:
        """Declare a topic of type 'pkg/msg/Type'; its schema text comes from the ROS prefix."""
        if topic in self._channels:
            return
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=schema_text(type_name).encode()
            )
        metadata = {"offered_qos_profiles": qos_yaml} if qos_yaml else {}
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
            metadata=metadata,
        )
        self._sequence[topic] = 0

    def has_channel(self, topic: str) -> bool:
        return topic in self._channels

    def count(self, topic: str) -> int:
        """Messages written on `topic` so far."""
        return self._sequence.get(topic, 0)

    def write(self, topic: str, cdr: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        self._writer.add_message(
            channel_id=self._channels[topic], log_time=log_time_ns, data=cdr,
            publish_time=publish_time_ns, sequence=self._sequence[topic],
        )
        self._sequence[topic] += 1
        self.messages_written += 1
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Finish the open chunk and flush it to disk if the last flush is old enough."""
        now = time.monotonic()
        if not self._closed and now - self._last_flush >= self._flush_every_s:
            self._writer.flush()
            self._last_flush = now

    def close(self) -> None:
        """Write the summary and footer; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._stream.close()
