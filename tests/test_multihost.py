"""Issue 15: distributed training across hosts, with Linux network namespaces as the hosts.

The trainer runs in one namespace, two simulator groups in another, joined only by a veth
link the test creates (addresses on that link only); DDS discovery and traffic cross it as
between machines (`../shared/notes/ros2-across-network-namespaces.md`).  Each side is its own
`hrmr launch` (`--trainer-only`, `--group k`), sharing a keyring and a run id, as the README
tells users to run it on real machines."""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
REPO = Path(__file__).parents[1]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def two_hosts():
    """Namespaces (trainer host, simulator host) joined by one veth link; always removed."""
    tag = f"{os.getpid() % 10000}{secrets.randbelow(100)}"
    hosts = (f"hrmr_t{tag}", f"hrmr_s{tag}")
    subnet = f"10.{200 + secrets.randbelow(50)}.{secrets.randbelow(250)}"
    try:
        for ns in hosts:
            _ip("netns", "add", ns)
        _ip("link", "add", f"vt{tag}", "type", "veth", "peer", "name", f"vs{tag}")
        for ns, dev, host in ((hosts[0], f"vt{tag}", 1), (hosts[1], f"vs{tag}", 2)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{subnet}.{host}/24", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
        yield hosts
    finally:
        for ns in hosts:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def _host_env(domain: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "RMW_"))}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
               PYTHONPATH=str(REPO))
    return env


def test_trainer_and_groups_on_different_hosts(two_hosts, tmp_path):
    from hrmr_msgs_py.auth import create_keyring
    from hrmr_nodes.launcher import keyring_identities
    from policies.config import MEPPOConfig, ModelConfig, RunConfig
    from policies.trainer import Trainer
    from sim_node.config import ScenarioConfig

    trainer_host, sim_host = two_hosts
    scenario = ScenarioConfig.builtin("square_crossing").replace(
        num_robots=2, num_targets=None, num_obstacles=0)
    policy = tmp_path / "init.pt"
    Trainer(scenario, ModelConfig(hidden=32), MEPPOConfig(),
            RunConfig(num_envs=1, steps_per_update=8)).save(policy)
    (tmp_path / "short.yaml").write_text("max_steps: 30\n")
    ring = create_keyring(tmp_path / "ring", keyring_identities(2))
    domain = 120 + secrets.randbelow(40)
    common = ["launch", "--train", "--groups", "2", "--robots", "2", "--obstacles", "0",
              "--episodes", "2", "--policy", str(policy), "--scenario-file",
              str(tmp_path / "short.yaml"), "--keyring", str(ring), "--run-id",
              str(1 + secrets.randbelow(1 << 40)), "--domain-id", str(domain),
              "--force-domain", "--steps-per-update", "16", "--no-progress",
              "--step-deadline", "10", "--hop-deadline", "2"]
    hrmr = [sys.executable, "-m", "hrmr_nodes.cli"]

    def on(host: str, *args: str, name: str) -> subprocess.Popen:
        return subprocess.Popen(
            ["ip", "netns", "exec", host, *hrmr, *common, *args,
             "--train-output", str(tmp_path / f"{name}.pt")],
            env=_host_env(domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=tmp_path, start_new_session=True)

    procs = {"trainer": on(trainer_host, "--trainer-only", name="trainer")}
    procs["group0"] = on(sim_host, "--group", "0", name="g0")
    procs["group1"] = on(sim_host, "--group", "1", name="g1")
    outs = {}
    try:
        for name in ("group0", "group1", "trainer"):
            outs[name], _ = procs[name].communicate(timeout=240)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    for name, proc in procs.items():
        assert proc.returncode == 0, (name, outs.get(name, "")[-4000:])
    trainer = next(line for line in outs["trainer"].splitlines() if line.startswith("trainer:"))
    assert int(re.search(r"trainer: (\d+) updates", trainer).group(1)) >= 1, trainer
    groups = re.search(r"by group \[(.*)\]", trainer).group(1).split("; ")
    assert [g.split(":")[0] for g in groups] == ["env_0", "env_1"], trainer
    for text in groups:  # both hosts' transitions crossed the link and were accounted
        assert text.endswith("(adds up)") and int(re.search(r"used (\d+)", text).group(1)) > 0
    for name, episodes in (("group0", "0, 1"), ("group1", "2, 3")):
        out = outs[name]
        assert "success_rate" in out and "FAILED" not in out, out[-3000:]
        for episode in episodes.split(", "):
            assert f"episode {episode}:" in out, out[-3000:]
    # the robots across the link loaded the trainer's inline updates
    by_version = eval(re.search(r"by policy version (\{[^}]*\})", trainer).group(1))
    assert len(by_version) >= 2, trainer
