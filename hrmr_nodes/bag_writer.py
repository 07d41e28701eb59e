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


def bag_file(path: Path) -> Path:
    """The MCAP file of a recording: `path` itself, or the file a rosbag2 folder's
    `metadata.yaml` names (else its only `.mcap`)."""
    path = Path(path)
    if not path.is_dir():
        return path
    import yaml

    try:
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return path / Path(info["relative_file_paths"][0]).name
    except (OSError, KeyError, IndexError, TypeError, yaml.YAMLError):
        files = sorted(path.glob("*.mcap"))
        return files[0] if len(files) == 1 else path / "metadata.yaml"


class BagWriter:
    """Write CDR messages of named ROS types to one MCAP file; with `folder`, that file is
    inside a rosbag2 folder whose `metadata.yaml` is written when the bag closes (what
    `ros2 bag info/play` and rosbags' reader expect)."""

    def __init__(self, path: Path, flush_every_s: float = 0.25, chunk_size: int = 256 * 1024,
                 folder: Path | None = None, custom_data: dict[str, str] | None = None):
        self.folder = None if folder is None else Path(folder)
        self.custom_data = dict(custom_data or {})
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: BinaryIO = self.path.open("wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._topics: dict[str, tuple[str, str]] = {}  # topic -> (type, offered QoS YAML)
        self._times: list[int] = []  # first and last log time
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
        self._topics[topic] = (type_name, qos_yaml)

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
        if not self._times:
            self._times = [log_time_ns, log_time_ns]
        self._times = [min(self._times[0], log_time_ns), max(self._times[1], log_time_ns)]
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
        if self.folder is not None:
            self._write_metadata()

    def _write_metadata(self) -> None:
        """rosbag2's `metadata.yaml` (version 8: QoS as a YAML string, as in the channels),
        written atomically."""
        import yaml

        start, end = self._times or [0, 0]
        def span() -> dict:  # a fresh dict each time: no YAML anchors in the file
            return {"starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": end - start}}

        info = {
            "version": 8, "storage_identifier": "mcap", **span(),
            "message_count": self.messages_written,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": kind, "serialization_format": "cdr",
                                    "offered_qos_profiles": qos, "type_description_hash": ""},
                 "message_count": self._sequence[topic]}
                for topic, (kind, qos) in self._topics.items()],
            "compression_format": "", "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{"path": self.path.name, **span(), "message_count": self.messages_written}],
            "custom_data": self.custom_data, "ros_distro": "jazzy",
        }
        target = self.folder / "metadata.yaml"
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        tmp.replace(target)
