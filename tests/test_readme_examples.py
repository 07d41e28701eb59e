"""Issue 14: every `hrmr` example of the README runs as written, at small sizes.

Each command is taken from the README (`tests.test_sim_eval._readme_commands`), shrunk by the
rules below (fewer episodes, steps and repeats, shorter episodes; the flags and paths are the
README's). The examples fall into chains (`CHAINS`): the commands of a chain run in README
order in one scratch folder whose `policies/` is the repository's, so that what one example
writes (a bag, a trained policy) is there for the next. Chains share nothing, so each is a
test of its own and pytest-xdist runs them side by side. A size or chain rule that no longer
matches an example fails: a new README example needs both."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_sim_eval import _readme_commands

REPO = Path(__file__).parents[1]
SHORT_EPISODES = ["--set", "max_steps=12"]
TRAIN_SMALL = ["--num-envs", "2", "--steps-per-update", "16", "--epochs", "1", "--no-progress"]

# (command prefix, {flag: small value}, extra arguments); first matching prefix wins
SMALL: list[tuple[str, dict[str, str], list[str]]] = [
    ("hrmr launch --train --trainer-only", {"--episodes": "1"}, ["--no-progress"]),
    ("hrmr launch --train --group", {"--episodes": "1"}, [*SHORT_EPISODES, "--no-progress"]),
    ("hrmr launch --train", {"--episodes": "1", "--robots": "2"},
     [*SHORT_EPISODES, "--no-progress"]),
    ("hrmr launch", {"--episodes": "1"}, ["--episodes", "1", *SHORT_EPISODES, "--no-progress"]),
    ("hrmr keyring", {}, []),
    ("hrmr eval", {"--episodes": "2"}, ["--episodes", "2"]),
    ("hrmr train --resume", {"--total-steps": "128"}, ["--no-progress"]),
    ("hrmr train --robots", {"--total-steps": "64"}, TRAIN_SMALL),
    ("hrmr train", {}, ["--out", "runs/tb_policy.pt", "--total-steps", "64", *TRAIN_SMALL]),
    ("hrmr experiments --list", {}, []),
    ("hrmr experiments", {"--episodes": "1"}, ["--episodes", "1"]),
    ("hrmr bench msgs", {}, ["--pings", "20", "--stream", "200"]),
    ("hrmr bench env", {"--envs": "8"}, ["--steps", "2", "--no-vmas"]),
    ("hrmr bench train-ros", {}, ["--groups", "1", "--lags", "1", "--episodes", "1",
                                  "--robots", "2", "--obstacles", "0"]),
    # one process mode: tests/test_bench_ros.py runs the other (processes, both auth modes)
    ("hrmr bench ros", {"--repeat": "1"}, ["--steps", "3", "--single-process"]),
    ("hrmr bench auth", {}, ["--repeats", "10"]),
    ("hrmr plot", {}, []),
    ("hrmr bag", {}, []),
    ("hrmr average", {}, []),
]

# (command prefix, chain); first matching prefix wins. What a chain's examples write and read:
# training: the trained policy (evaluated, resumed, plotted, fine-tuned twice and the two
# averaged); recording: the bags of
# `make run` and of the first launch example (plotted, verified, recovered); multihost: the
# keyring and the trainer the two groups feed.
CHAINS: list[tuple[str, str]] = [
    ("hrmr train", "training"),
    ("hrmr plot --curves", "training"),
    ("hrmr eval --policy runs/r3o3", "training"),
    ("hrmr average", "training"),
    ("hrmr plot", "recording"),
    ("hrmr bag", "recording"),
    ("hrmr launch --robots 3 --policy", "recording"),
    ("hrmr keyring", "multihost"),
    ("hrmr launch --train --trainer-only", "multihost"),
    ("hrmr launch --train --group", "multihost"),
    # a "chain" that names a test: that test runs the example with its flags at small sizes,
    # and running it here too would only repeat its minutes
    ("hrmr launch --robots 3 --episodes 20 --foxglove",
     "tests/test_foxglove.py::test_launch_serves_markers_and_odometry_in_sim_time"),
    ("hrmr launch", "launch"),
    ("hrmr eval", "evaluation"),
    ("hrmr experiments", "evaluation"),
    ("hrmr bench train-ros", "bench"),
    ("hrmr bench train", "tests/test_bench_train.py::test_bench_train_reports_each_size"),
    ("hrmr bench", "bench"),
]
# longest first (they start first under pytest-xdist)
CHAIN_NAMES = ["launch", "bench", "evaluation", "multihost", "recording", "training"]

WRITTEN = {
    "recording": ["runs/five.mcap", "runs/episode0.png", "runs/latest_episode2.png",
                  "runs/fixed.mcap"],
    "training": ["runs/r3o3/policy.pt", "runs/r3o3/curve.png"],
    "evaluation": ["runs/orca3.json"],
    "bench": ["runs/bench_msgs.json"],
}
WRITTEN_FOLDERS = {"training": ["runs/tb", "runs/plots"]}


def shrink(command: str) -> list[str]:
    """The README command with the small sizes: a flag's value replaced where the rule names
    it (and the flag is there), the rule's extra arguments added at the end (argparse keeps
    the last value of a repeated flag)."""
    argv = shlex.split(command)
    rule = next((r for r in SMALL if command.startswith(r[0])), None)
    if rule is None:
        pytest.fail(f"no size rule for the README example: {command}")
    prefix, values, extra = rule
    out = []
    i = 0
    while i < len(argv):
        out.append(argv[i])
        if argv[i] in values:
            out.append(values[argv[i]])
            i += 2
            continue
        if argv[i] == "--robots" and prefix == "hrmr bench ros":  # 5 10 20 -> 2
            out.append("2")
            i += 1
            while i < len(argv) and not argv[i].startswith("--"):
                i += 1
            continue
        i += 1
    return out + extra


def chain_of(command: str) -> str:
    chain = next((name for prefix, name in CHAINS if command.startswith(prefix)), None)
    if chain is None:
        pytest.fail(f"no chain rule for the README example: {command}")
    return chain


def chain_commands(chain: str) -> list[str]:
    """The chain's README examples in README order, the training example first: the
    evaluation and plotting examples read what it writes."""
    commands = [c for c in _readme_commands() if chain_of(c) == chain]
    return sorted(commands, key=lambda c: not c.startswith("hrmr train --robots"))


def _prepare(folder: Path) -> None:
    """What the README assumes is there: the repository's policies and a ROS parameters
    file."""
    (folder / "policies").symlink_to(REPO / "policies")
    (folder / "my_params.yaml").write_text(
        "/**:\n  ros__parameters:\n    future_steps_kept: 3\n")


@pytest.mark.slow(minutes=4)
@pytest.mark.parametrize("chain", CHAIN_NAMES)
def test_every_readme_example_runs_at_small_sizes(chain, tmp_path, ros_domain):
    commands = chain_commands(chain)
    assert commands, f"no README example is in the chain {chain!r} any more"
    _prepare(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    hrmr = [sys.executable, "-m", "hrmr_nodes.cli"]

    def run(argv: list[str], timeout: float = 900) -> str:  # `experiments all`: minutes
        done = subprocess.run(hrmr + argv, cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=timeout)
        assert done.returncode == 0, (" ".join(["hrmr", *argv]), done.stdout[-3000:],
                                      done.stderr[-3000:])
        return done.stdout

    # the multi-host example: the README's exports (this machine as every host), the trainer
    # in the background while the groups run, as on separate hosts
    hosts_env = {**env, "ROS_DOMAIN_ID": str(ros_domain),
                 "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    trainer: list[subprocess.Popen] = []

    if chain == "recording":  # what `make run` leaves (the plot and bag examples read it)
        run(["launch", "--robots", "2", "--episodes", "3", "--record", "runs/latest",
             *SHORT_EPISODES, "--no-progress"])
    durations: list[tuple[float, str]] = []
    for command in commands:
        began = time.monotonic()
        argv = shrink(command)[1:]
        if argv[:2] == ["bag", "recover"]:  # a recording cut short, as a killed recorder leaves
            bag = tmp_path / "runs" / "five.mcap"
            data = bag.read_bytes()
            (tmp_path / "runs" / "killed.mcap").write_bytes(data[: len(data) * 2 // 3])
        if "--trainer-only" in argv:
            trainer.append(subprocess.Popen(hrmr + argv + ["--domain-id", str(ros_domain),
                                                           "--force-domain"],
                                            cwd=tmp_path, env=hosts_env,
                                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                            text=True))
        elif "--group" in argv:
            done = subprocess.run(hrmr + argv + ["--domain-id", str(ros_domain),
                                                 "--force-domain"], cwd=tmp_path,
                                  env=hosts_env, capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, (command, done.stdout[-3000:], done.stderr[-3000:])
        else:
            run(argv)
        if trainer and argv[:2] == ["launch", "--train"] and argv.count("--group") and (
                argv[argv.index("--group") + 1] == "1"):  # the last group: the trainer ends
            out, _ = trainer[0].communicate(timeout=120)
            assert trainer[0].returncode == 0, out[-3000:]
            assert "(adds up)" in out, out[-3000:]
        durations.append((time.monotonic() - began, command))
    for seconds, command in sorted(durations, reverse=True)[:5]:
        print(f"{seconds:6.1f} s  {command}")  # the slowest, shown with -s (or on failure)
    for written in WRITTEN.get(chain, []):
        assert (tmp_path / written).is_file(), written
    for folder in WRITTEN_FOLDERS.get(chain, []):
        assert any((tmp_path / folder).iterdir()), folder


def test_every_readme_example_has_a_size_rule_and_a_chain():
    for command in _readme_commands():
        chain = chain_of(command)
        if "::" in chain:  # run by that test: it must exist and run the example's flags
            path, name = chain.split("::")
            source = (REPO / path).read_text()
            words = shlex.split(command)[1:]
            flags = [i for i, w in enumerate(words) if w.startswith("--")]
            subcommand = words[:flags[0]] if flags else words
            assert f"def {name}(" in source, (command, chain)
            assert ", ".join(f'"{w}"' for w in subcommand) in source, (command, chain)
            assert all(f'"{flag}"' in source for flag in words if flag.startswith("--")), (
                command, chain)
        else:
            assert chain in CHAIN_NAMES, command
            assert shrink(command)[0] == "hrmr"
