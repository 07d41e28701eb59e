"""The Python side of hrmr_msgs: numpy <-> message conversion (`convert`), topic names
(`topics`), QoS profiles (`qos`) and message-definition text for MCAP schemas (`schemas`).

`convert`, `topics` and `schemas` do not import rclpy; `qos` does.
"""

from hrmr_msgs_py.convert import MessageError, from_msg, to_msg

__all__ = ["MessageError", "from_msg", "to_msg"]
