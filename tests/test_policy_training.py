"""Checkpoints (round trip, exact resume, corrupt files), controller, CSV, a real learning run."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from policies.checkpoint import CheckpointError, load_checkpoint
from policies.config import MEPPOConfig, ModelConfig, RunConfig
from policies.controller import load_controller
from policies.trainer import Trainer
from sim_node import BatchedNavEnv, ScenarioConfig

torch.set_num_threads(1)


def _scenario(robots=1, obstacles=0):
    return ScenarioConfig.builtin("square_crossing").replace(
        num_robots=robots, num_obstacles=obstacles
    )


def _tiny(robots=2, obstacles=1, **run):
    run = {"num_envs": 2, "steps_per_update": 12, "total_steps": 48, "seed": 3, **run}
    return Trainer(
        _scenario(robots, obstacles),
        ModelConfig(hidden=16),
        MEPPOConfig(epochs=1, minibatches=2),
        RunConfig(**run),
    )


def _weights(trainer):
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


def test_resume_continues_exactly(tmp_path):
    straight = _tiny()
    straight.train_update()
    straight.train_update()
    first = _tiny()
    first.train_update()
    first.save(tmp_path / "a.pt")
    resumed = Trainer.from_checkpoint(tmp_path / "a.pt")
    assert resumed.update_index == 1 and resumed.global_step == 24
    resumed.train_update()
    for k, v in _weights(straight).items():
        torch.testing.assert_close(resumed.model.state_dict()[k], v, rtol=0, atol=0)


def test_run_writes_csv_and_checkpoint(tmp_path):
    trainer = _tiny()
    rows = trainer.run(out=tmp_path / "p.pt", log_csv=tmp_path / "p.csv", progress=False)
    assert len(rows) == 2
    with open(tmp_path / "p.csv") as f:
        logged = list(csv.DictReader(f))
    assert [int(r["update"]) for r in logged] == [1, 2]
    data = load_checkpoint(tmp_path / "p.pt")
    assert data["counters"]["global_step"] == 48
    assert not (tmp_path / "p.pt.tmp").exists()
    # resume with a larger budget appends rows 3..4
    more = Trainer.from_checkpoint(tmp_path / "p.pt", total_steps=96)
    more.run(out=tmp_path / "p.pt", log_csv=tmp_path / "p.csv", progress=False)
    with open(tmp_path / "p.csv") as f:
        assert [int(r["update"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]


def test_tensorboard_events_beside_the_csv(tmp_path):
    """Issue 14: training curves in TensorBoard too (read back with its own reader), the
    same numbers as the CSV, and a resumed run continues the curve."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    board = tmp_path / "tb"
    _tiny().run(out=tmp_path / "p.pt", log_csv=tmp_path / "p.csv", progress=False,
                tensorboard=board)
    Trainer.from_checkpoint(tmp_path / "p.pt", total_steps=96).run(
        out=tmp_path / "p.pt", log_csv=tmp_path / "p.csv", progress=False, tensorboard=board)
    events = EventAccumulator(str(board))
    events.Reload()
    assert {"train/loss", "train/reward_ex", "train/alpha"} <= set(events.Tags()["scalars"])
    loss = events.Scalars("train/loss")
    assert [e.step for e in loss] == [24, 48, 72, 96]
    with open(tmp_path / "p.csv") as f:
        logged = [float(r["loss"]) for r in csv.DictReader(f)]
    assert [e.value for e in loss] == pytest.approx(logged, rel=1e-5)


def test_snapshots_keep_the_checkpoint_of_every_kth_update(tmp_path):
    trainer = _tiny(total_steps=72, snapshot_every=2)
    trainer.run(out=tmp_path / "p.pt", progress=False)
    kept = sorted(path.name for path in tmp_path.glob("p_u*.pt"))
    assert kept == ["p_u2.pt"]
    assert load_checkpoint(tmp_path / "p_u2.pt")["counters"]["update"] == 2
    assert load_checkpoint(tmp_path / "p.pt")["counters"]["update"] == 3


def test_controller_acts_on_the_real_env(tmp_path):
    trainer = _tiny(robots=3, obstacles=2)
    trainer.save(tmp_path / "c.pt")
    env = BatchedNavEnv(_scenario(3, 2), num_envs=2, seed=0)
    obs = env.reset()
    for deterministic in (True, False):
        controller = load_controller(tmp_path / "c.pt", deterministic=deterministic)
        controller.reset(env)
        speed, turn, target = controller.act(env, obs)
        assert speed.shape == turn.shape == target.shape == (2, 3)
        assert (speed >= 0).all() and (speed <= env.config.v_pref + 1e-6).all()
        assert (np.abs(turn) <= env.config.max_turn + 1e-6).all()
        assert target.dtype == np.int64
    a = load_controller(tmp_path / "c.pt").act(env, obs)
    b = load_controller(tmp_path / "c.pt").act(env, obs)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_bad_checkpoints_give_clear_errors(tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(CheckpointError, match="missing.pt"):
        load_controller(missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="garbage.pt.*not a readable checkpoint") as refused:
        load_controller(garbage)
    assert "weights_only" not in str(refused.value)  # torch's advice to unpickle it is dropped
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "hrmr-navi-checkpoint", "payload": object()}, pickled)
    with pytest.raises(CheckpointError, match="pickled.pt.*other than tensors") as refused:
        load_controller(pickled)
    assert "weights_only" not in str(refused.value)
    trainer = _tiny()
    good = tmp_path / "good.pt"
    trainer.save(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_controller(truncated)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="other.pt.*not an HRMR-Navi checkpoint"):
        load_controller(other)
    data = torch.load(good, weights_only=True)
    data["model_config"]["hidden"] = 32  # weights are 16-wide
    mismatched = tmp_path / "mismatched.pt"
    torch.save(data, mismatched)
    with pytest.raises(CheckpointError, match="mismatched.pt.*do not match"):
        load_controller(mismatched)
    data["model_config"]["no_such_field"] = 1
    torch.save(data, mismatched)
    with pytest.raises(CheckpointError, match="mismatched.pt.*no_such_field"):
        load_controller(mismatched)


def _success(trainer, episodes=32):
    from policies.controller import PolicyController
    from sim_node.evaluate import evaluate

    controller = PolicyController(trainer.model, deterministic=True)
    result = evaluate(controller, trainer.scenario, episodes=episodes, seed=1000)
    return result.metrics["success_rate"]


@pytest.mark.slow
def test_learning_one_robot_no_obstacles():
    """A short real MEPPO run measurably improves success (1 robot, 0 obstacles)."""
    trainer = Trainer(
        _scenario(1, 0),
        ModelConfig(hidden=64),
        MEPPOConfig(),
        RunConfig(num_envs=8, steps_per_update=320, total_steps=8 * 320 * 8, seed=0),
    )
    before = _success(trainer)
    rows = trainer.run(progress=False)
    after = _success(trainer)
    assert before <= 0.3, before
    assert after >= 0.8, (after, [r["success_rate"] for r in rows])


def test_lr_final_decays_the_step_size_linearly_and_survives_resume(tmp_path):
    trainer = Trainer(_scenario(2, 1), ModelConfig(hidden=16),
                      MEPPOConfig(epochs=1, minibatches=2, learning_rate=1e-3, lr_final=0.0),
                      RunConfig(num_envs=2, steps_per_update=12, total_steps=48, seed=3))
    assert [trainer.learning_rate_at(s) for s in (0, 24, 48, 96)] == pytest.approx(
        [1e-3, 5e-4, 0.0, 0.0])
    trainer.train_update()
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    trainer.save(tmp_path / "a.pt")
    resumed = Trainer.from_checkpoint(tmp_path / "a.pt")
    assert resumed.meppo_config.lr_final == 0.0
    before = _weights(resumed)
    resumed.train_update()  # at step 24: half the step size, the weights move
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(5e-4)
    assert any((resumed.model.state_dict()[k] != v).any() for k, v in before.items())
    before = _weights(resumed)
    resumed.train_update()  # at step 48 = total_steps: a step size of 0 moves nothing
    assert resumed.optimizer.param_groups[0]["lr"] == 0.0
    for k, v in before.items():
        torch.testing.assert_close(resumed.model.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="lr_final"):
        MEPPOConfig(learning_rate=1e-4, lr_final=1e-3)


def test_recipe_speed_entropy_weight_reads_the_checkpoint_or_the_default():
    from policies.config import recipe_speed_entropy_weight, to_dict

    trained = {"meppo_config": to_dict(MEPPOConfig(speed_entropy_weight=0.25))}
    assert recipe_speed_entropy_weight(trained) == 0.25
    assert recipe_speed_entropy_weight({"meppo_config": {}}) == 1.0  # predates the option
    assert recipe_speed_entropy_weight(None) == 1.0


@pytest.mark.slow
def test_hrmr_train_resume_without_total_steps_keeps_the_runs_budget(tmp_path):
    """`--resume` alone used to replace the run's budget with --total-steps' default (2M):
    the run went on past its end, with its --lr-final schedule stretched to 2M steps."""
    import subprocess
    import sys

    out = tmp_path / "p.pt"
    base = [sys.executable, "-m", "hrmr_nodes.cli", "train", "--no-progress", "--threads", "1"]
    first = subprocess.run(base + ["--robots", "2", "--obstacles", "1", "--num-envs", "2",
                                   "--steps-per-update", "12", "--total-steps", "48",
                                   "--lr-final", "0", "--out", str(out)],
                           capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr
    again = subprocess.run(base + ["--resume", str(out)], capture_output=True, text=True,
                           timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    state = torch.load(out, weights_only=True)
    assert state["run_config"]["total_steps"] == 48
    assert state["counters"]["global_step"] == 48
    longer = subprocess.run(base + ["--resume", str(out), "--total-steps", "72"],
                            capture_output=True, text=True, timeout=300)
    assert longer.returncode == 0, longer.stdout + longer.stderr
    state = torch.load(out, weights_only=True)
    assert state["run_config"]["total_steps"] == 72
    assert state["counters"]["global_step"] == 72


def test_a_resumed_log_with_an_older_header_gets_the_new_columns(tmp_path):
    """A run logged before `gap` existed and resumed now: the header gains the column, the
    old rows are kept (without it) and the rows of updates to be redone are dropped."""
    import csv

    from policies.trainer import CSV_FIELDS, _truncate_csv

    old = list(CSV_FIELDS[:-1])
    log = tmp_path / "run.csv"
    with open(log, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(old)
        for update in (1, 2, 3):
            writer.writerow([update] + [0.5] * (len(old) - 1))
    _truncate_csv(log, 2)
    with open(log, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=CSV_FIELDS).writerow(
            {k: 3 if k == "update" else 0.25 for k in CSV_FIELDS})
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["update"] for r in rows] == ["1", "2", "3"]
    assert rows[0]["gap"] is None and rows[2]["gap"] == "0.25"
    assert list(rows[0]) == list(CSV_FIELDS)
