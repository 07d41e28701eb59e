"""Read a CommMessage's routing fields straight from its CDR bytes, before deserialising.

Why: every robot hears the whole shared `/comm` channel, and with 20 robots in one process
each step delivers about 800 radio messages of which a robot uses a handful; building the
Python message of each one (`deserialize_message`) was a quarter of a 20-robot step
(cProfile of `hrmr bench ros --single-process`).  Robots subscribe to `/comm` raw and drop
most messages on these four integers alone.

Only the layout our nodes send is read (little-endian CDR, header frame "world"); anything
else returns None and gets the full deserialisation and checks, so a crafted message can
make a robot do more work, never skip a check.
"""

from __future__ import annotations

import struct

from hrmr_msgs_py.convert import FRAME_ID

_CDR_LE = b"\x00\x01"
_FRAME = FRAME_ID.encode() + b"\x00"
_FRAME_AT = 4 + 8  # after the encapsulation and the stamp (int32 sec, uint32 nanosec)
_FRAME_FIELD = struct.pack("<I", len(_FRAME)) + _FRAME  # the string's length, then its bytes
_ROUTING_AT = 4 + ((8 + 4 + len(_FRAME) + 3) // 4) * 4  # the next 4-aligned offset
_ROUTING = struct.Struct("<IIIB")  # sender_id, episode, step, hop


def comm_routing(wire: bytes) -> tuple[int, int, int, int] | None:
    """(sender_id, episode, step, hop) of a serialised CommMessage, or None if the bytes are
    not laid out as our nodes send them."""
    if (wire[:2] != _CDR_LE or len(wire) < _ROUTING_AT + _ROUTING.size
            or wire[_FRAME_AT:_FRAME_AT + len(_FRAME_FIELD)] != _FRAME_FIELD):
        return None
    return _ROUTING.unpack_from(wire, _ROUTING_AT)
