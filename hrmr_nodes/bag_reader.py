"""Read our MCAP bags back, decoded, including files whose writer was killed mid-run.

A complete file is read through its index; a truncated one (no summary, no footer) is read
record by record up to its last complete chunk, which is what the recorder's chunk-by-chunk
flushing guarantees to be there.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory


def iter_messages(
    path: Path, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, Any]]:
    """(topic, log_time_ns, decoded message) in file order; tolerant of a truncated tail."""
    wanted = set(topics) if topics is not None else None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Any] = {}
    factory = DecoderFactory()

    def decode(message: Message) -> tuple[str, int, Any] | None:
        channel = channels.get(message.channel_id)
        if channel is None or (wanted is not None and channel.topic not in wanted):
            return None
        if message.channel_id not in decoders:
            decoders[message.channel_id] = factory.decoder_for(
                channel.message_encoding, schemas.get(channel.schema_id)
            )
        return channel.topic, message.log_time, decoders[message.channel_id](message.data)

    from hrmr_nodes.bag_writer import bag_file

    with bag_file(path).open("rb") as stream:
        records = StreamReader(stream, skip_magic=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError):
                return  # truncated tail of a killed writer: everything before it was read
            inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [
                record
            ]
            for item in inner:
                if isinstance(item, Schema):
                    schemas[item.id] = item
                elif isinstance(item, Channel):
                    channels[item.id] = item
                elif isinstance(item, Message):
                    decoded = decode(item)
                    if decoded is not None:
                        yield decoded
