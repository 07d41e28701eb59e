"""`hrmr bench auth`: the cost of tagging and checking our messages, side by side with
Ed25519 signatures.

Figures per message type (a realistic one: a 5-robot observation, a 128-d CommMessage, a
command): microseconds to serialise it (what publishing costs anyway); to serialise and tag it
(our scheme, HMAC-SHA256 per link) for one receiver and for four (a robot's typical radio
neighbours); to check it at a receiver; and, as the reference the scheme was chosen against,
an Ed25519 signature and its verification over the same bytes (the `cryptography` package).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=500, help="operations timed per figure")


def _samples() -> dict:
    import numpy as np
    from hrmr_msgs.msg import CommMessage, Observation, RobotCommand

    from hrmr_msgs_py.convert import to_msg
    from hrmr_msgs_py.samples import message_class, sample_data

    rng = np.random.default_rng(0)
    obs = sample_data(message_class("Observation"), rng, rows=5)
    comm = sample_data(message_class("CommMessage"), rng, rows=128)
    command = sample_data(message_class("RobotCommand"), rng)
    for data in (obs, comm, command):
        data.pop("auth", None)
    return {"Observation (5 robots)": to_msg(Observation, obs),
            "CommMessage (d = 128)": to_msg(CommMessage, comm),
            "RobotCommand": to_msg(RobotCommand, command)}


def _median_us(fn, repeats: int) -> float:
    import statistics

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e6


def run(args: argparse.Namespace) -> dict:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from rclpy.serialization import deserialize_message, serialize_message

    from hrmr_msgs_py.auth import Keyring, Signer, Verifier, create_keyring
    from hrmr_nodes.machine import machine_info, machine_line

    robots = [f"robot_{i}" for i in range(4)]
    with tempfile.TemporaryDirectory() as tmp:
        ring = create_keyring(Path(tmp) / "k", ["simulator", *robots])
        signer = Signer(Keyring.load(ring, "simulator"))
        verifier = Verifier(Keyring.load(ring, "robot_0"))
    ed_key = Ed25519PrivateKey.generate()
    ed_public = ed_key.public_key()
    figures = {"machine": machine_info(), "repeats": args.repeats, "messages": {}}
    print(machine_line())
    print(f"{'message':<24} {'bytes':>6} {'serialise':>10} {'tag x1':>7} {'tag x4':>7} "
          f"{'check':>6} {'Ed25519 sign':>13} {'verify':>7}   (microseconds)")
    for name, msg in _samples().items():
        wire = signer.sign(msg, ["robot_0"])
        received = deserialize_message(wire, type(msg))
        data = wire[:-32]
        signature = ed_key.sign(data)
        row = {
            "bytes": len(wire),
            "serialise_us": _median_us(lambda m=msg: serialize_message(m), args.repeats),
            "tag_4_us": _median_us(lambda m=msg: signer.sign(m, robots), args.repeats),
            "tag_1_us": _median_us(lambda m=msg: signer.sign(m, ["robot_0"]), args.repeats),
            "check_us": _median_us(  # the replay test is its last step: it runs in full
                lambda m=received, w=wire: verifier._reason(m, w, {"simulator"}, "bench"),
                args.repeats),
            "ed25519_sign_us": _median_us(lambda d=data: ed_key.sign(d), args.repeats),
            "ed25519_verify_us": _median_us(
                lambda d=data, s=signature: ed_public.verify(s, d), args.repeats),
        }
        figures["messages"][name] = row
        print(f"{name:<24} {row['bytes']:>6} {row['serialise_us']:>10.1f} "
              f"{row['tag_1_us']:>7.1f} {row['tag_4_us']:>7.1f} {row['check_us']:>6.1f} "
              f"{row['ed25519_sign_us']:>13.1f} {row['ed25519_verify_us']:>7.1f}")
    return figures
