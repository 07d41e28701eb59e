"""In-process batched training (Algorithm 2): rollout -> GAE -> MEPPO/PPO2 update, repeated.

`Trainer` owns the model, optimiser, RNG and counters; `run()` trains up to the step budget
with a tqdm bar, a CSV row per update and atomic checkpoints.  Every update starts fresh
episodes (`env.reset(seed=...)` seeded by (run seed, update index)); an episode still running
at the end of a rollout is bootstrapped with V(s_T).  So an update is a pure function of the
weights, the optimiser state, the update index and the action generator, all of which a
checkpoint holds: `--resume` continues exactly where the run stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from policies.allocator import reuse_freed_blocks
from policies.checkpoint import CheckpointError, load_checkpoint, load_model_state, save_checkpoint
from policies.config import MEPPOConfig, ModelConfig, RunConfig, from_dict, model_config_of, to_dict
from policies.distributed import Workers
from policies.gap_loss import GapKinematics
from policies.meppo import (
    SINGLE,
    Rollout,
    objective_entropy,
    stack_obs,
    update,
    update_log_alpha,
)
from policies.model import HRMRNavi, TorchObs, batched_forward, from_env_action, to_env_action
from policies.safety_filter import DEFAULT_GRID, filter_env_commands, parse_grid

CSV_FIELDS = (
    "update",
    "steps",
    "wall_s",
    "steps_per_s",
    "robots",
    "obstacles",
    "episodes",
    "mean_episode_reward",
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "reward_ex",
    "loss",
    "policy",
    "value",
    "entropy",
    "approx_kl",
    "clip_frac",
    "alpha",
    "teacher",
    "taught",
    "gap",
)


_RANK_SEED = 7919
"""offset of worker k's seeds (environments, episodes, sampling) from worker 0's"""


def make_env(scenario, num_envs: int, seed: int):
    """The batched simulator (sim_node, issue 3)."""
    from sim_node import BatchedNavEnv

    return BatchedNavEnv(scenario, num_envs=num_envs, seed=seed, auto_reset=True)


def _outcome(result, env_index: int) -> str:
    """'success' | 'collision' | 'timeout' of an env whose episode ended in this step."""
    if bool(result.success[env_index]):
        return "success"
    if bool(result.collision[env_index]):
        return "collision"
    return "timeout"


@dataclass
class EpisodeStats:
    """Outcomes and per-robot mean returns (extrinsic reward) of episodes finished in a rollout."""

    returns: list = field(default_factory=list)
    outcomes: list = field(default_factory=list)

    def across(self, workers: Workers) -> EpisodeStats:
        """Every worker's episodes (their counts and sums, one collective); a single
        process's own."""
        if workers.world == 1:
            return self
        totals = workers.sum_(torch.tensor(
            [len(self.outcomes), float(np.sum(self.returns)) if self.returns else 0.0]
            + [self.outcomes.count(o) for o in ("success", "collision", "timeout")],
            dtype=torch.float64))
        return _SummedStats(*(float(x) for x in totals))

    def summary(self) -> dict:
        n = len(self.outcomes)

        def rate(name):
            return self.outcomes.count(name) / n if n else math.nan

        return {
            "episodes": n,
            "mean_episode_reward": float(np.mean(self.returns)) if n else math.nan,
            "success_rate": rate("success"),
            "collision_rate": rate("collision"),
            "timeout_rate": rate("timeout"),
        }


@dataclass
class _SummedStats:
    """EpisodeStats of several workers, as counts."""

    episodes: float
    return_sum: float
    success: float
    collision: float
    timeout: float

    def summary(self) -> dict:
        n = int(self.episodes)

        def rate(count):
            return count / n if n else math.nan

        return {"episodes": n, "mean_episode_reward": self.return_sum / n if n else math.nan,
                "success_rate": rate(self.success), "collision_rate": rate(self.collision),
                "timeout_rate": rate(self.timeout)}


def collect_rollout(
    env, model: HRMRNavi, obs, steps: int, max_turn: float, generator, gamma: float = 0.9,
    speed_entropy_weight: float = 1.0, teacher_horizon: int = 0, teacher_robots: str = "none",
    teacher_envs: int = 0, teacher_margin: float = 0.0, teacher_true_paths: bool = False,
    teacher_until_arrival: bool = False, teacher_grid: tuple[int, int] = DEFAULT_GRID,
    teacher_side: str = "nearest",
):
    """`steps` batched env steps with sampled actions -> (Rollout, EpisodeStats, next obs).

    A robot cut off by the step limit is bootstrapped: gamma * V(final obs) enters
    `rollout.bootstrap` at that step (its return ends there, `done`).
    teacher_horizon > 0: each step's deterministic commands also go through
    `policies.safety_filter` (that many steps ahead), and the rollout carries its labels
    (`teacher_raw`, `teacher_mask`); the executed actions are the sampled ones all the same.
    teacher_robots: which other robots the filter avoids too (`safety_filter.ROBOT_CHOICES`).
    teacher_envs: the first that many envs execute the deterministic policy instead; their
    robot-steps are labelled (`teacher_valid`) but not valid for PPO, and their episodes are
    not in the stats (`MEPPOConfig.teacher_envs`).  teacher_margin, teacher_true_paths: the
    filter's margin [m] and whether it takes the obstacles' true future
    (`MEPPOConfig.teacher_margin`, `MEPPOConfig.teacher_prediction`);
    teacher_until_arrival: its lines end on a free target (`MEPPOConfig.teacher_until`);
    teacher_grid: its candidates (`MEPPOConfig.teacher_grid`); teacher_side: which of the
    safest it labels with (`MEPPOConfig.teacher_side`).
    """
    if teacher_envs and not teacher_horizon:
        raise ValueError("teacher_envs needs teacher_horizon > 0: their labels are all they give")
    stored: list[TorchObs] = []
    keys = ("raw", "target", "log_prob", "value", "entropy", "reward", "done", "valid")
    keys = keys + ("bootstrap",)
    if teacher_horizon:
        keys = keys + ("teacher_raw", "teacher_mask") + (("teacher_valid",) if teacher_envs else ())
    buf: dict[str, list] = {k: [] for k in keys}
    stats = EpisodeStats()
    with torch.no_grad():
        for _ in range(steps):
            tobs = TorchObs.from_numpy(obs)
            out = batched_forward(model, tobs, generator=generator)
            if teacher_envs:  # the sampled forward first: the generator's draws stay the same
                out = _deterministic_in_front(model, tobs, out, teacher_envs)
            speed, turn = to_env_action(out.raw, tobs.ego[..., 3], max_turn,
                                        model.config.speed_headroom)
            if teacher_horizon:
                _label_with_teacher(env, out, tobs, max_turn, model.config.speed_headroom,
                                    teacher_horizon, teacher_robots, buf, teacher_margin,
                                    teacher_true_paths, teacher_until_arrival, teacher_grid,
                                    teacher_side)
            result = env.step(speed.numpy(), turn.numpy(), out.target.numpy())
            reward = np.asarray(result.reward, dtype=np.float32)
            active = np.asarray(obs.active, dtype=bool)
            episode_done = np.asarray(result.episode_done, dtype=bool)
            done = np.asarray(result.robot_done, dtype=bool) | episode_done[:, None]
            for b in np.flatnonzero(episode_done[teacher_envs:]) + teacher_envs:
                stats.returns.append(float(result.episode_reward[b]))
                stats.outcomes.append(_outcome(result, int(b)))
            bootstrap = torch.zeros(reward.shape)
            cut = np.asarray(result.truncated, dtype=bool)[:, None] & active
            cut &= ~np.asarray(result.arrived, dtype=bool) & ~np.asarray(result.collided, bool)
            if cut.any():
                final = batched_forward(model, TorchObs.from_numpy(result.final_obs)).value
                bootstrap = torch.where(torch.from_numpy(cut), gamma * final, bootstrap)
            buf["bootstrap"].append(bootstrap)
            stored.append(tobs)
            buf["raw"].append(out.raw)
            buf["target"].append(out.target)
            buf["log_prob"].append(out.log_prob)
            buf["value"].append(out.value)
            buf["entropy"].append(objective_entropy(out, speed_entropy_weight))
            buf["reward"].append(torch.from_numpy(reward))
            buf["done"].append(torch.from_numpy(done))
            valid = tobs.active.clone()
            if teacher_envs:
                buf["teacher_valid"].append(tobs.active.clone())
                valid[:teacher_envs] = False
            buf["valid"].append(valid)
            obs = result.obs
        last_value = batched_forward(model, TorchObs.from_numpy(obs), generator=generator).value
    data = {k: torch.stack(v) for k, v in buf.items()}
    return Rollout(obs=stack_obs(stored), last_value=last_value, **data), stats, obs


def _deterministic_in_front(model, tobs: TorchObs, out, count: int):
    """`out` with its first `count` envs replaced by the deterministic policy's output (raw =
    mean, the most likely target). The update reads only their mean, in the teacher's term,
    and recomputes it from the stored observations."""
    front = batched_forward(model, tobs.map(lambda x: x[:count]), deterministic=True)
    return type(out)(**{
        name: torch.cat([getattr(front, name), value[count:]])
        if isinstance(value, torch.Tensor) else value
        for name, value in out.__dict__.items()
    })


def _label_with_teacher(env, out, tobs, max_turn: float, speed_headroom: float, horizon: int,
                        robots: str, buf: dict[str, list], margin: float = 0.0,
                        true_paths: bool = False, until_arrival: bool = False,
                        grid: tuple[int, int] = DEFAULT_GRID, side: str = "nearest") -> None:
    """The safety teacher's label of this step (before the env moves): the filter's command
    where it replaced the deterministic one."""
    v_pref = tobs.ego[..., 3]
    mean_speed, mean_turn = to_env_action(out.mean, v_pref, max_turn, speed_headroom)
    speed, turn, replaced = filter_env_commands(env, mean_speed.numpy(), mean_turn.numpy(),
                                                horizon, margin, true_paths, robots,
                                                until_arrival, grid, side)
    raw = from_env_action(torch.from_numpy(speed).to(out.mean.dtype),
                          torch.from_numpy(turn).to(out.mean.dtype), v_pref, max_turn,
                          speed_headroom)
    buf["teacher_raw"].append(raw)
    buf["teacher_mask"].append(torch.from_numpy(replaced) & tobs.active)


class Trainer:
    """Model + Adam + counters + generator; `run()` trains, `state_dict()` is the checkpoint."""

    def __init__(
        self,
        scenario,
        model_config: ModelConfig | None = None,
        meppo_config: MEPPOConfig | None = None,
        run_config: RunConfig | None = None,
        env_factory=make_env,
        workers: Workers = SINGLE,
    ):
        reuse_freed_blocks()  # see policies.allocator: the update's activations page-fault
        self.scenario = scenario
        self.workers = workers
        self.model_config = model_config or ModelConfig()
        self.meppo_config = meppo_config or MEPPOConfig()
        self.run_config = run_config or RunConfig()
        if self.model_config.speed_headroom > 1.0 and self.meppo_config.speed_entropy_weight > 0.0:
            # the speed entropy is that of the uncapped command: above the cap its bonus would
            # pay for spread that changes nothing the robot does
            raise ValueError(
                f"speed_headroom {self.model_config.speed_headroom} > 1 needs "
                f"speed_entropy_weight 0 (got {self.meppo_config.speed_entropy_weight}): the "
                "speed entropy is that of the uncapped command (--speed-entropy-weight 0)")
        envs_each = self.run_config.num_envs // workers.world
        if self.meppo_config.teacher_envs >= envs_each:
            raise ValueError(f"teacher_envs {self.meppo_config.teacher_envs} leaves no sampled "
                             f"env of the {envs_each} each worker runs")
        self.env_factory = env_factory
        torch.manual_seed(self.run_config.seed)
        self.model = HRMRNavi(self.model_config).eval()
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=self.meppo_config.learning_rate
        )
        if self.run_config.num_envs % workers.world:
            raise ValueError(f"num_envs {self.run_config.num_envs} does not split over "
                             f"{workers.world} workers")
        self.generator = torch.Generator().manual_seed(
            self.run_config.seed + 1 + _RANK_SEED * workers.rank)
        self.worker_generators: list[torch.Tensor] = []
        """every worker's generator state, when resumed from a multi-worker checkpoint"""
        self.update_index = 0
        self.global_step = 0
        self.log_alpha = math.log(self.meppo_config.alpha)
        self.wall_s = 0.0
        self._env = None
        self._env_counts = None
        self.fresh_optimizer = False

    # ---- checkpoints -------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "model_config": to_dict(self.model_config),
            "meppo_config": to_dict(self.meppo_config),
            "run_config": to_dict(self.run_config),
            "scenario": self.scenario.to_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {
                "update": self.update_index,
                "global_step": self.global_step,
                "log_alpha": self.log_alpha,
                "wall_s": self.wall_s,
            },
            "rng": {"generator": self.generator.get_state(),
                    **({"workers": self.worker_generators} if self.worker_generators else {})},
        }

    def save(self, path: str | Path) -> None:
        save_checkpoint(path, self.state_dict())

    @classmethod
    def from_checkpoint(cls, path: str | Path, env_factory=make_env, weights_only_ok=False,
                        workers: Workers = SINGLE, **overrides) -> Trainer:
        """Rebuild a trainer exactly as it was saved; `overrides` replace run_config fields
        (e.g. total_steps, threads).  `weights_only_ok`: a shipped checkpoint (weights and
        counters, no optimiser or generator state) starts a fresh Adam and generator instead
        of failing; `trainer.fresh_optimizer` says so."""
        from sim_node.config import ScenarioConfig

        data = load_checkpoint(path)
        try:
            scenario = ScenarioConfig.from_dict(data["scenario"])
            model_cfg = model_config_of(data["model_config"])
            meppo_cfg = from_dict(MEPPOConfig, data["meppo_config"])
            run_cfg = from_dict(RunConfig, {**data["run_config"], **overrides})
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: bad configuration in checkpoint: {exc}") from exc
        trainer = cls(scenario, model_cfg, meppo_cfg, run_cfg, env_factory, workers)
        load_model_state(path, trainer.model, data["model"])
        trainer.fresh_optimizer = weights_only_ok and ("optimizer" not in data or "rng" not in data)
        try:
            if not trainer.fresh_optimizer:
                trainer.optimizer.load_state_dict(data["optimizer"])
                states = list(data["rng"].get("workers", []))
                if len(states) == workers.world:  # the same workers: each continues its own
                    trainer.generator.set_state(states[workers.rank])
                    trainer.worker_generators = states
                elif workers.main:  # else the others start fresh streams
                    trainer.generator.set_state(data["rng"]["generator"])
            counters = data["counters"]
            trainer.update_index = int(counters["update"])
            trainer.global_step = int(counters["global_step"])
            trainer.log_alpha = float(counters["log_alpha"])
            trainer.wall_s = float(counters["wall_s"])
        except (KeyError, ValueError, RuntimeError, TypeError) as exc:
            raise CheckpointError(f"{path}: cannot restore training state: {exc}") from exc
        return trainer

    # ---- training ----------------------------------------------------------------------
    def counts_at(self, step: int) -> tuple[int, int]:
        """(robots, obstacles) at `step`: the scenario's, or the curriculum stage's."""
        robots, obstacles = self.scenario.num_robots, self.scenario.n_obstacles
        for start, n_robots, n_obstacles in sorted(self.run_config.curriculum):
            if step >= start:
                robots, obstacles = int(n_robots), int(n_obstacles)
        return robots, obstacles

    def _env_for(self, counts: tuple[int, int]):
        if self._env is None or self._env_counts != counts:
            scenario = self.scenario
            if counts != (scenario.num_robots, scenario.n_obstacles):
                scenario = scenario.replace(
                    num_robots=counts[0], num_targets=None, num_obstacles=counts[1]
                )
            self._env = self.env_factory(scenario, self.run_config.num_envs // self.workers.world,
                                         self.run_config.seed + _RANK_SEED * self.workers.rank)
            self._env_counts = counts
            self._max_turn = scenario.max_turn
        return self._env

    def apply_update(self, rollout: Rollout, env_steps: int) -> tuple[dict, float]:
        """The learning step shared by `hrmr train` and the ROS trainer node: MEPPO/PPO2
        update on `rollout`, the temperature step, counters.  Returns (loss parts, alpha)."""
        cfg = self.meppo_config
        if cfg.gap_max_robots and rollout.valid.shape[-1] > cfg.gap_max_robots:
            cfg = dataclasses.replace(cfg, gap_weight=0.0, gap_max_robots=0)
        alpha = math.exp(self.log_alpha)
        for group in self.optimizer.param_groups:  # not the step size a loaded Adam state holds
            group["lr"] = self.learning_rate_at(self.global_step)
        kinematics = GapKinematics(self.scenario.dt, self.scenario.max_turn,
                                   self.model.config.speed_headroom, self.scenario.d_min)
        parts = update(self.model, self.optimizer, rollout, cfg, alpha, self.generator,
                       chunk=self.run_config.update_chunk, workers=self.workers,
                       kinematics=kinematics)
        if cfg.auto_alpha:
            self.log_alpha = update_log_alpha(
                self.log_alpha, parts["rollout_entropy"], cfg.target_entropy, cfg.alpha_lr
            )
        self.update_index += 1
        self.global_step += int(env_steps)
        return parts, alpha

    def learning_rate_at(self, step: int) -> float:
        """The step size of the update that starts at env step `step` (`lr_final`'s schedule)."""
        cfg = self.meppo_config
        if cfg.lr_final is None:
            return cfg.learning_rate
        done = min(1.0, step / max(1, self.run_config.total_steps))
        return cfg.learning_rate + (cfg.lr_final - cfg.learning_rate) * done

    def train_update(self) -> dict:
        """One iteration: fresh episodes, rollout, update; returns the CSV row."""
        run, cfg = self.run_config, self.meppo_config
        start = time.perf_counter()
        counts = self.counts_at(self.global_step)
        env = self._env_for(counts)
        obs = env.reset(seed=run.seed * 1_000_003 + self.update_index
                        + _RANK_SEED * 1_000_003 * self.workers.rank)
        rollout, stats, _ = collect_rollout(
            env, self.model, obs, run.steps_per_update, self._max_turn, self.generator, cfg.gamma,
            cfg.speed_entropy_weight, cfg.teacher_horizon if cfg.teacher_weight > 0 else 0,
            cfg.teacher_robots, cfg.teacher_envs, cfg.teacher_margin,
            cfg.teacher_prediction == "true", cfg.teacher_until == "arrival",
            parse_grid(cfg.teacher_grid), cfg.teacher_side,
        )
        stats = stats.across(self.workers)
        parts, alpha = self.apply_update(rollout, run.batch_steps)
        elapsed = time.perf_counter() - start
        self.wall_s += elapsed
        row = {
            "update": self.update_index,
            "steps": self.global_step,
            "wall_s": round(self.wall_s, 3),
            "steps_per_s": run.batch_steps / elapsed,
            "robots": counts[0],
            "obstacles": counts[1],
            **stats.summary(),
            "alpha": alpha,
        }
        row.update({k: parts[k] for k in CSV_FIELDS if k in parts and k not in row})
        return row

    def run(
        self,
        out: str | Path | None = None,
        log_csv: str | Path | None = None,
        progress: bool = True,
        stop_requested=None,
        tensorboard: str | Path | None = None,
    ) -> list[dict]:
        """Train until run_config.total_steps, or until `stop_requested()` (checked between
        updates, e.g. after a SIGTERM) is true; checkpoint every few minutes and at the end.
        `tensorboard`: also write every CSV column as a TensorBoard scalar there (x: steps)."""
        from tqdm import tqdm

        run = self.run_config
        rows: list[dict] = []
        writer = None
        csv_file = None
        main = self.workers.main
        if not main:  # only the main worker writes and shows anything
            out = log_csv = tensorboard = None
            progress = False
        board = None
        if tensorboard is not None:
            from torch.utils.tensorboard import SummaryWriter

            board = SummaryWriter(log_dir=str(tensorboard), purge_step=self.global_step + 1)
        if log_csv is not None:
            log_csv = Path(log_csv)
            log_csv.parent.mkdir(parents=True, exist_ok=True)
            fresh = not log_csv.exists() or self.update_index == 0
            if not fresh:
                _truncate_csv(log_csv, self.update_index)
            csv_file = open(log_csv, "w" if fresh else "a", newline="")  # noqa: SIM115
            writer = csv.DictWriter(csv_file, fieldnames=CSV_FIELDS, extrasaction="ignore")
            if fresh:
                writer.writeheader()
        bar = tqdm(
            total=run.total_steps,
            initial=min(self.global_step, run.total_steps),
            unit="step",
            unit_scale=True,
            disable=not progress,
            dynamic_ncols=True,
        )
        last_save = time.monotonic()
        saved_at = -1
        success_ema = math.nan
        try:
            while self.global_step < run.total_steps:
                if self.workers.agree(stop_requested is not None and stop_requested()):
                    if self.workers.world > 1:  # every worker is between updates: gather
                        self.worker_generators = self.workers.gather_generators(self.generator)
                    if out is not None:
                        self.save(out)
                        saved_at = self.update_index
                    break
                row = self.train_update()
                rows.append(row)
                if writer is not None:
                    writer.writerow(row)
                    csv_file.flush()
                if board is not None:
                    for key in CSV_FIELDS[3:]:
                        value = row.get(key)
                        if isinstance(value, int | float) and math.isfinite(value):
                            board.add_scalar(f"train/{key}", value, row["steps"])
                    board.flush()
                if not math.isnan(row["success_rate"]):
                    success_ema = (
                        row["success_rate"]
                        if math.isnan(success_ema)
                        else 0.7 * success_ema + 0.3 * row["success_rate"]
                    )
                bar.update(min(run.batch_steps, run.total_steps - bar.n))
                bar.set_postfix(
                    upd=row["update"],
                    rew=f"{row['mean_episode_reward']:.3f}",
                    succ=f"{row['success_rate']:.2f}",
                    sps=f"{row['steps_per_s']:.0f}",
                    refresh=False,
                )
                snapshot = run.snapshot_every > 0 and self.update_index % run.snapshot_every == 0
                due = self.workers.agree(time.monotonic() - last_save >= run.checkpoint_every_s
                                         or self.global_step >= run.total_steps)
                if (snapshot or due) and self.workers.world > 1:  # every worker takes part
                    self.worker_generators = self.workers.gather_generators(self.generator)
                if out is not None and snapshot:
                    self.save(snapshot_path(out, self.update_index))
                if out is not None and due:
                    self.save(out)
                    last_save = time.monotonic()
                    saved_at = self.update_index
        finally:
            bar.close()
            if csv_file is not None:
                csv_file.close()
            if board is not None:
                board.close()
            if out is not None and saved_at != self.update_index:
                self.worker_generators = []  # interrupted: the other workers restart fresh
                self.save(out)
        return rows


def run_worker(rank: int, world: int, port: int, start: str, threads: int) -> None:
    """Worker `rank` of a data-parallel `hrmr train --workers`: the main worker's trainer
    (from the checkpoint `start` it wrote), its own share of the envs, no files, no output.
    Ctrl-C is the main worker's to handle; when it goes, this one ends."""
    import signal

    from policies.distributed import join, leave

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    trainer = Trainer.from_checkpoint(start, workers=Workers(rank, world))
    workers = join(rank, world, port)
    try:
        trainer.run(out=None, log_csv=None, progress=False)
    except RuntimeError:  # the main worker ended (interrupted or failed): nothing to add
        pass
    finally:
        leave(workers)


def snapshot_path(out: str | Path, update: int) -> Path:
    """Where `--snapshot-every` keeps the checkpoint of an update: beside OUT, `_u<update>`."""
    out = Path(out)
    return out.with_name(f"{out.stem}_u{update}{out.suffix}")


def _truncate_csv(path: Path, updates: int) -> None:
    """Keep the header and the rows of the first `updates` updates (drop rows a resumed run
    will redo).  A header written before columns were added at its end (`gap`, say) is
    brought up to `CSV_FIELDS`, so the resumed rows sit under their names; the old rows
    leave the new columns empty."""
    with open(path, newline="") as f:
        lines = f.readlines()
    header = lines[0].rstrip("\r\n").split(",")
    if len(header) < len(CSV_FIELDS) and tuple(header) == CSV_FIELDS[:len(header)]:
        lines[0] = ",".join(CSV_FIELDS) + "\r\n"
    keep = [lines[0]] + [
        ln
        for ln in lines[1:]
        if ln.split(",", 1)[0].isdigit() and int(ln.split(",", 1)[0]) <= updates
    ]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(keep))
    os.replace(tmp, path)
