"""Data-parallel training (`hrmr train --workers`, issue 11): W processes, one update."""

from __future__ import annotations

import csv
import multiprocessing
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.config import MEPPOConfig, ModelConfig
from policies.distributed import free_port, join, leave
from policies.meppo import Rollout, stack_obs, update
from policies.model import HRMRNavi, TorchObs, batched_forward
from policies.synthetic import random_observation
from policies.trainer import EpisodeStats

T, B, N = 4, 4, 3


def _rollout() -> tuple[HRMRNavi, Rollout]:
    """A model and a rollout of B envs with some invalid robots, the same in every process."""
    torch.manual_seed(0)
    model = HRMRNavi(ModelConfig(hidden=16)).eval()
    rng = np.random.default_rng(0)
    obs = stack_obs([TorchObs.from_numpy(random_observation(rng, B, N, 2)) for _ in range(T)])
    with torch.no_grad():
        out = batched_forward(model, obs.map(lambda x: x.reshape(T * B, *x.shape[2:])))
    shape = (T, B, N)
    gen = torch.Generator().manual_seed(1)
    valid = torch.rand(shape, generator=gen) > 0.3
    rollout = Rollout(
        obs=obs, raw=out.raw.reshape(*shape, 2), target=out.target.reshape(shape),
        log_prob=out.log_prob.reshape(shape), value=out.value.reshape(shape),
        entropy=out.entropy.reshape(shape), reward=torch.randn(shape, generator=gen),
        done=torch.rand(shape, generator=gen) > 0.8, valid=valid,
        last_value=torch.randn(B, N, generator=gen),
    )
    return model, rollout


def _envs(rollout: Rollout, envs: slice) -> Rollout:
    """One worker's share: the rollout's envs `envs` (dim 1; last_value's dim 0)."""
    fields = {k: (v if k == "obs" or v is None else
                  v[envs] if k == "last_value" else v[:, envs])
              for k, v in rollout.__dict__.items()}
    fields["obs"] = rollout.obs.map(lambda x: x[:, envs])
    return Rollout(**fields)


CONFIG = MEPPOConfig(epochs=2, minibatches=1)  # one minibatch: no sampling order to differ


def _update(model, rollout, workers=None, chunk=0) -> dict:
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    kwargs = {} if workers is None else {"workers": workers}
    return update(model, opt, rollout, CONFIG, alpha=0.05,
                  generator=torch.Generator().manual_seed(0), chunk=chunk, **kwargs)


def _worker(rank: int, world: int, port: int, out: str) -> None:
    torch.set_num_threads(1)
    model, rollout = _rollout()
    share = slice(rank * B // world, (rank + 1) * B // world)
    workers = join(rank, world, port, timeout_s=60)
    try:
        stats = _update(model, _envs(rollout, share), workers, chunk=1)
        episodes = EpisodeStats([1.0 + rank], ["success" if rank else "collision"])
        summary = episodes.across(workers).summary()  # both workers' episodes, counted
        stats["_episodes"] = summary["episodes"] + summary["success_rate"]
        stats["_reward"] = summary["mean_episode_reward"]
    finally:
        leave(workers)
    torch.save({"params": torch.cat([p.detach().flatten() for p in model.parameters()]),
                "stats": torch.tensor([stats[k] for k in sorted(stats)], dtype=torch.float64)},
               out)


@pytest.mark.slow
def test_two_workers_make_the_single_process_update(tmp_path: Path) -> None:
    """Each worker holds half the envs; summed gradients, advantage statistics, centred
    entropy and loss parts make the update of one process over all envs."""
    model, rollout = _rollout()
    stats = _update(model, rollout)
    single = torch.cat([p.detach().flatten() for p in model.parameters()])
    context = multiprocessing.get_context("spawn")
    port = free_port()
    outs = [tmp_path / f"worker{r}.pt" for r in range(2)]
    procs = [context.Process(target=_worker, args=(r, 2, port, str(outs[r]))) for r in range(2)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=120)
        assert proc.exitcode == 0
    results = [torch.load(out, weights_only=True) for out in outs]
    assert torch.equal(results[0]["params"], results[1]["params"])  # the workers agree
    assert torch.allclose(results[0]["params"], single, atol=1e-5)
    stats.update(_episodes=2 + 0.5, _reward=1.5)  # episodes 2, success 1 of 2, returns 1, 2
    expected = torch.tensor([stats[k] for k in sorted(stats)], dtype=torch.float64)
    assert torch.allclose(results[0]["stats"], expected, atol=1e-5)
    assert not torch.allclose(single, torch.cat(
        [p.detach().flatten() for p in _rollout()[0].parameters()]))  # it did learn


@pytest.mark.slow
def test_hrmr_train_with_two_workers_checkpoints_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "p.pt"
    base = [sys.executable, "-m", "hrmr_nodes.cli", "train", "--no-progress", "--workers", "2"]
    done = subprocess.run(base + ["--robots", "2", "--obstacles", "1", "--num-envs", "4",
                                  "--steps-per-update", "40", "--total-steps", "320",
                                  "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "x 2 workers" in done.stdout
    state = torch.load(out, weights_only=True)
    assert state["counters"]["global_step"] == 320 and len(state["rng"]["workers"]) == 2
    done = subprocess.run(base + ["--resume", str(out), "--total-steps", "480"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    with open(out.with_suffix(".csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["update"]) for r in rows] == [1, 2, 3]
    assert all(int(r["steps"]) == 160 * (i + 1) for i, r in enumerate(rows))
    bad = subprocess.run(base + ["--num-envs", "3", "--total-steps", "10", "--out",
                                 str(tmp_path / "q.pt")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "does not split over 2 workers" in bad.stderr


@pytest.mark.slow
def test_sigterm_stops_training_between_updates_with_a_checkpoint(tmp_path: Path) -> None:
    """`kill PID` (a run in the background, where Ctrl-C is ignored) lost the update in
    progress and left the workers running: now every worker stops after the current update
    and the checkpoint holds exactly the updates in the CSV."""
    import signal
    import time

    out = tmp_path / "p.pt"
    train = subprocess.Popen(
        [sys.executable, "-m", "hrmr_nodes.cli", "train", "--no-progress", "--workers", "2",
         "--robots", "2", "--obstacles", "1", "--num-envs", "4", "--steps-per-update", "40",
         "--total-steps", "1000000", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 120
        log = out.with_suffix(".csv")
        while not (log.is_file() and len(log.read_text().splitlines()) >= 3):
            assert time.monotonic() < end and train.poll() is None, "no update logged"
            time.sleep(0.2)
        train.send_signal(signal.SIGTERM)
        output, _ = train.communicate(timeout=60)
    finally:
        if train.poll() is None:
            train.kill()
    assert train.returncode == 0, output
    assert "stopped (SIGTERM) after update" in output and "Traceback" not in output, output
    state = torch.load(out, weights_only=True)
    with open(log) as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["update"]) == state["counters"]["update"] >= 2
    assert len(state["rng"]["workers"]) == 2
