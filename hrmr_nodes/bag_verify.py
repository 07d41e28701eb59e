"""Check every tagged message of a recorded bag against the run's keyring (its master
secret, which gives every link's key).

Why: the recorder stores messages as they travelled (CDR with their Auth block), so a bag
can be shown afterwards to hold only what the run's own nodes sent, in order.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

NOBODY = "addressed to nobody"
"""a radio message of a robot with no neighbours in range: no tag, and no node accepts it"""


def verify_bag(bag: Path, keyring: Path) -> dict[str, Counter]:
    """Per topic: how many messages verified ('ok') and how many were refused, by reason."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from hrmr_msgs_py.auth import Keyring, Verifier, allowed_senders
    from hrmr_msgs_py.convert import message_class

    verifier = Verifier(Keyring.load(keyring), run_id=None)  # the bag's run, checked by tag
    classes: dict[int, type | None] = {}
    counts: dict[str, Counter] = {}
    from hrmr_nodes.bag_writer import bag_file

    with open(bag_file(bag), "rb") as f:
        # file order = the order received: log times are sim time, shared by a whole step
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.id not in classes:
                classes[channel.id] = (message_class(schema.name)
                                       if schema.name.startswith("hrmr_msgs/") else None)
            cls = classes[channel.id]
            if cls is None:
                continue
            msg = deserialize_message(message.data, cls)
            allowed = allowed_senders(channel.topic, msg)
            if allowed is None:
                continue
            reason = verifier.check(msg, message.data, allowed, channel.topic)
            if reason == "not addressed here":  # (every tag is checked here): tagged for nobody
                reason = NOBODY
            counts.setdefault(channel.topic, Counter())[reason or "ok"] += 1
    return counts
