"""`hrmr bench msgs`: CommMessage exchange between two real processes over Fast DDS.

The measuring process publishes CommMessages (128-d query/key/value by default) on a ping
topic; an echo process, started here as a separate Python process on an isolated domain,
republishes each one on a pong topic.  Two phases:
- latency: one message in flight at a time, round-trip times -> p50/p99;
- throughput: pipelined, a window of 16 messages in flight; every echoed message counts
  twice (ping + pong), so messages/s counts what crossed the wire in both directions.
Both use the project's COMM QoS (best effort), as the robots do; losses are reported.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from hrmr_nodes.domains import pick_domain_id, ros_environment
from hrmr_nodes.machine import machine_info, machine_line

PING, PONG, READY = "/bench/ping", "/bench/pong", "/bench/ready"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dim", type=int, default=128, help="query/key/value length (128)")
    parser.add_argument("--pings", type=int, default=1000, help="round trips timed (1000)")
    parser.add_argument("--stream", type=int, default=5000, help="messages streamed (5000)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain (free one)")
    parser.add_argument("--timeout", type=float, default=1.0, help="per round trip wait [s]")


def _comm_message(dim: int, rng: np.random.Generator):
    from hrmr_msgs.msg import CommMessage

    from hrmr_msgs_py.convert import to_msg

    vectors = rng.normal(size=(3, dim)).astype(np.float32)
    return to_msg(CommMessage, dict(
        stamp_ns=0, sender_id=0, episode=0, step=0, hop=0, sender_position=np.zeros(2),
        query=vectors[0], key=vectors[1], value=vectors[2],
    ))


def _echo(domain_id: int, seconds: float) -> int:
    """The echo process: republish every ping as a pong until told to stop or time runs out."""
    import rclpy
    from hrmr_msgs.msg import CommMessage
    from std_msgs.msg import Empty

    from hrmr_msgs_py.qos import COMM_QOS, CONTROL_QOS

    rclpy.init(domain_id=domain_id)
    node = rclpy.create_node("bench_msgs_echo")
    pong = node.create_publisher(CommMessage, PONG, COMM_QOS)
    node.create_subscription(CommMessage, PING, pong.publish, COMM_QOS)
    ready = node.create_publisher(Empty, READY, CONTROL_QOS)
    deadline = time.monotonic() + seconds
    try:
        while rclpy.ok() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            ready.publish(Empty())
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass  # terminated by the measuring process: the normal end
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def run(args: argparse.Namespace) -> dict:
    import rclpy
    from hrmr_msgs.msg import CommMessage
    from std_msgs.msg import Empty

    from hrmr_msgs_py.qos import COMM_QOS, CONTROL_QOS

    domain_id = args.domain_id if args.domain_id is not None else pick_domain_id()
    echo = subprocess.Popen(
        [sys.executable, "-m", "hrmr_nodes.bench_msgs", "--echo", str(domain_id)],
        env=ros_environment(domain_id),
    )
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node("bench_msgs", context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        received: list[tuple[int, float]] = []
        node.create_subscription(
            CommMessage, PONG, lambda m: received.append((m.step, time.perf_counter())), COMM_QOS
        )
        ready: list[bool] = []
        node.create_subscription(Empty, READY, lambda _m: ready.append(True), CONTROL_QOS)
        ping = node.create_publisher(CommMessage, PING, COMM_QOS)
        msg = _comm_message(args.dim, np.random.default_rng(0))

        deadline = time.monotonic() + 20.0
        while not (ready and ping.get_subscription_count() > 0):
            if time.monotonic() > deadline or echo.poll() is not None:
                raise RuntimeError("echo process did not come up on the DDS domain in 20 s")
            executor.spin_once(timeout_sec=0.05)
        # warm-up: the first samples pay for discovery of the reverse path
        _round_trips(executor, ping, msg, received, 50, args.timeout, first_step=10**6)

        rtts, lost = _round_trips(executor, ping, msg, received, args.pings, args.timeout, 0)
        rate, stream_lost = _stream(executor, ping, msg, received, args.stream)
    finally:
        echo.terminate()
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
        rclpy.shutdown(context=context)

    rtt_us = np.asarray(rtts) * 1e6
    figures = {
        "benchmark": "msgs",
        "message": "hrmr_msgs/CommMessage",
        "vector_dim": args.dim,
        "message_bytes": 3 * 4 * args.dim + 60,
        "qos": "best effort, keep last 64",
        "stream_window": 16,
        "rmw": "rmw_fastrtps_cpp",
        "round_trips": len(rtts),
        "round_trips_lost": lost,
        "rtt_p50_us": float(np.percentile(rtt_us, 50)) if len(rtts) else None,
        "rtt_p99_us": float(np.percentile(rtt_us, 99)) if len(rtts) else None,
        "rtt_mean_us": float(rtt_us.mean()) if len(rtts) else None,
        "stream_messages": args.stream,
        "stream_lost": stream_lost,
        "messages_per_s": rate,
        "machine": machine_info(),
    }
    print(machine_line())
    print(f"CommMessage with {args.dim}-d Q/K/V over Fast DDS, two processes, domain {domain_id}")
    print(f"  round trip: p50 {figures['rtt_p50_us']:.0f} us, p99 {figures['rtt_p99_us']:.0f} us "
          f"({len(rtts)} timed, {lost} lost)")
    print(f"  throughput: {rate:,.0f} messages/s (ping + pong; {stream_lost} of "
          f"{args.stream} lost)")
    return figures


def _round_trips(executor, ping, msg, received, count, timeout, first_step):
    rtts: list[float] = []
    lost = 0
    for i in range(count):
        msg.step = first_step + i
        received.clear()
        sent = time.perf_counter()
        ping.publish(msg)
        while True:
            executor.spin_once(timeout_sec=0.0005)
            hit = [t for step, t in received if step == msg.step]
            if hit:
                rtts.append(hit[0] - sent)
                break
            if time.perf_counter() - sent > timeout:
                lost += 1
                break
    return rtts, lost


def _stream(executor, ping, msg, received, count, window=16, stall_s=0.2):
    """Pipelined exchange: up to `window` messages in flight (so no queue overflows);
    returns messages/s counting ping and pong, and how many were lost."""
    received.clear()
    first_step = 2 * 10**6
    sent = done = 0
    start = last_progress = time.perf_counter()
    lost = 0
    while done + lost < count:
        while sent < count and sent - done - lost < window:
            msg.step = first_step + sent
            ping.publish(msg)
            sent += 1
        executor.spin_once(timeout_sec=0.001)
        echoed = sum(1 for step, _ in received if step >= first_step)
        now = time.perf_counter()
        if echoed > done:
            done, last_progress = echoed, now
        elif now - last_progress > stall_s:  # the rest of this window was dropped
            lost += sent - done - lost
            last_progress = now
    elapsed = time.perf_counter() - start
    return 2 * done / elapsed, lost


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--echo":
        raise SystemExit(_echo(int(sys.argv[2]), seconds=600.0))
    raise SystemExit("usage: python -m hrmr_nodes.bench_msgs --echo DOMAIN_ID (internal)")
