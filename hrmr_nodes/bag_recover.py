"""Recover a recording whose writer died (SIGKILL, power loss): like `ros2 bag reindex`.

A killed recorder leaves an MCAP file without summary and footer, which seeking readers
(`mcap.reader.make_reader`, rosbags) refuse.  Its flushed chunks are intact (each has its
own CRC), so a streaming pass reads every record up to the first damaged one, and the same
schemas, channels and messages are written to a new, complete and indexed file (written
to a temporary name and renamed: never half a file).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass
class RecoverReport:
    messages: int
    channels: int
    stopped_at: str
    """why the pass ended: 'end of file' for a complete input, else the damage found"""


def recover_bag(src: Path, dst: Path) -> RecoverReport:
    from mcap.records import Channel, Header, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("recover writes a new file: OUT must differ from IN")
    tmp = dst.with_name(dst.name + ".tmp")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = 0
    stopped_at = "end of file"
    with open(src, "rb") as f_in, open(tmp, "wb") as f_out:
        writer = Writer(f_out, compression=CompressionType.ZSTD)
        started = False
        try:
            for record in StreamReader(f_in, validate_crcs=True).records:
                if isinstance(record, Header):
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                elif not started:
                    raise ValueError("no MCAP header")
                elif isinstance(record, Schema):
                    schema_ids[record.id] = writer.register_schema(
                        name=record.name, encoding=record.encoding, data=record.data)
                elif isinstance(record, Channel):
                    channel_ids[record.id] = writer.register_channel(
                        topic=record.topic, message_encoding=record.message_encoding,
                        schema_id=schema_ids.get(record.schema_id, 0),
                        metadata=dict(record.metadata))
                elif isinstance(record, Message) and record.channel_id in channel_ids:
                    writer.add_message(
                        channel_id=channel_ids[record.channel_id], log_time=record.log_time,
                        data=record.data, publish_time=record.publish_time,
                        sequence=record.sequence)
                    messages += 1
        except Exception as exc:  # truncated or corrupt tail: keep what came before it
            stopped_at = f"{type(exc).__name__}: {exc}".strip()
        if not started:
            tmp.unlink(missing_ok=True)
            raise ValueError(f"{src}: not an MCAP file ({stopped_at})")
        writer.finish()
    os.replace(tmp, dst)
    return RecoverReport(messages=messages, channels=len(channel_ids), stopped_at=stopped_at)
