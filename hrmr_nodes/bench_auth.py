"""`hrmr bench auth`: the cost of signing and verifying our messages, side by side with HMAC.

Figures per message type (a realistic one: a 5-robot observation, a 128-d CommMessage, a
command): microseconds to build its canonical bytes, to sign them with Ed25519, to verify,
and, for comparison, one HMAC-SHA256 over the same bytes (what a per-link shared-key scheme
would cost per receiver).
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
    import hashlib
    import hmac

    from hrmr_msgs_py.auth import Keyring, Signer, Verifier, canonical_bytes, create_keyring
    from hrmr_nodes.machine import machine_info, machine_line

    with tempfile.TemporaryDirectory() as tmp:
        ring = create_keyring(Path(tmp) / "k", ["simulator"])
        signer = Signer(Keyring.load(ring, "simulator"))
        verifier = Verifier(Keyring.load(ring))
    key = b"k" * 32
    figures = {"machine": machine_info(), "repeats": args.repeats, "messages": {}}
    print(machine_line())
    print(f"{'message':<24} {'bytes':>6} {'canonical us':>13} {'sign us':>8} {'verify us':>10} "
          f"{'HMAC us':>8}")
    for name, msg in _samples().items():
        data = canonical_bytes(msg)
        signer.sign(msg)
        row = {
            "bytes": len(data),
            "canonical_us": _median_us(lambda m=msg: canonical_bytes(m), args.repeats),
            "sign_us": _median_us(lambda m=msg: signer.sign(m), args.repeats),
            "verify_us": _median_us(lambda m=msg: verifier._reason(m, {"simulator"}, "bench"),
                                    args.repeats),
            "hmac_us": _median_us(lambda d=data: hmac.new(key, d, hashlib.sha256).digest(),
                                  args.repeats),
        }
        verifier.last_seq.clear()
        figures["messages"][name] = row
        print(f"{name:<24} {row['bytes']:>6} {row['canonical_us']:>13.1f} {row['sign_us']:>8.1f} "
              f"{row['verify_us']:>10.1f} {row['hmac_us']:>8.1f}")
    return figures
