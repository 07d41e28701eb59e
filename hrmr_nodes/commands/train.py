"""`hrmr train`: in-process batched MEPPO/PPO2 training."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
from pathlib import Path

from hrmr_nodes.commands import CommandError, renamed_flag, threads_flag


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train a policy in-process with MEPPO or PPO2 (batched environments)",
        description="Batched in-process training of HRMR-Navi and its variants. Writes the "
        "checkpoint to --out (atomically, every --checkpoint-every seconds and at the end) and "
        "a CSV row per update to --log (default: OUT with .csv).",
    )
    from policies.config import (
        GAP_DECAY_CHOICES,
        GAP_REDUCE_CHOICES,
        TEACHER_COMPONENTS,
        TEACHER_SPACES,
        UNTIL_CHOICES,
    )
    from policies.safety_filter import PREDICTIONS, ROBOT_CHOICES, SIDES
    from sim_node.config import add_scenario_arguments

    add_scenario_arguments(parser)
    renamed_flag(parser, "--params", "--scenario-file")
    g = parser.add_argument_group("training")
    g.add_argument("--algo", choices=("meppo", "ppo2"), default="meppo")
    g.add_argument(
        "--model", choices=("hrmr", "non-hierar", "lstm", "ta"), default="hrmr",
        help="hrmr: the paper's model; non-hierar: one GCN over all agents (ablation); lstm: "
        "GA3C-CADRL-style baseline (no communication); ta: TA-Policy-style baseline "
        "(docs/baselines.md)",
    )
    g.add_argument("--gcn-layers", type=int, default=2, help="relational GCN layers L")
    g.add_argument(
        "--max-observed", type=int, default=8, metavar="K",
        help="encode at most the K nearest observed robots and K nearest obstacles (the "
        "per-decision cost then does not grow with the crowd); 0 = all in range",
    )
    g.add_argument(
        "--max-targets", type=int, default=0, metavar="K",
        help="encode at most K target rows, unclaimed before claimed, nearest first (the "
        "target encoder's FLOPs then do not grow with the team); 0 = every target (the "
        "default: at 20 robots 8 saves 15%% of the FLOPs but no measurable time)",
    )
    g.add_argument(
        "--obstacle-closing", action="store_true",
        help="hrmr: f_o also reads, per obstacle, the relative velocity, closing speed, time "
        "to the closest approach and the surface gaps now and then (from the robot's own "
        "observation; a departure from the paper's inputs; with --init-from a checkpoint "
        "without them, the new columns start with zero weights)",
    )
    g.add_argument(
        "--clearance", action="store_true",
        help="the actor and critic heads also read, for a fan of 9 heading changes at v_pref "
        "and a stop, how soon each would touch an observed obstacle or robot moving "
        "straight on (what the safety filter decides from; a departure from the paper's "
        "inputs; with --init-from a checkpoint without them, the new columns start with zero "
        "weights)",
    )
    g.add_argument(
        "--clearance-gain", type=float, default=1.0, metavar="G",
        help="with --clearance: the heads read the columns times G, so that under Adam their "
        "weights move the output G times as fast as the rest of the network (a step size of "
        "their own); with --init-from a checkpoint trained at another gain, its clearance "
        "weights are rescaled so that training starts from the same policy",
    )
    g.add_argument(
        "--intents", action="store_true",
        help="the model reads the neighbours' intents (the target each observed robot heads "
        "for) for target deconfliction (hrmr only; with --init-from an older checkpoint its "
        "first layers are widened with zero weights)",
    )
    g.add_argument(
        "--last-turn", action="store_true",
        help="the model reads the robot's own heading change of the step before, so it can "
        "commit to one way round an obstacle instead of swinging between them (with "
        "--init-from a checkpoint without it, the new column starts with zero weights)",
    )
    g.add_argument(
        "--own-intent", action="store_true",
        help="with --intents: the model also reads which target the robot itself headed for "
        "at its last command, so it can commit to a choice (with --init-from a checkpoint "
        "without it, the new column starts with zero weights)",
    )
    g.add_argument(
        "--speed-headroom", type=float, default=1.0, metavar="KAPPA",
        help="speed command min((tanh u + 1) / 2 * KAPPA, 1) * v_pref: above 1, v_pref is "
        "reached at a finite pre-squash u (the plain tanh, 1, reaches it only "
        "asymptotically, where its gradient vanishes); in [1, 2]",
    )
    g.add_argument(
        "--hops", type=int, default=None,
        help="communication hops K (0 = none; default 2, and 0 for --model lstm)",
    )
    g.add_argument("--total-steps", type=int, default=None,
                   help="env steps budget (default 2,000,000; with --resume the checkpoint's, "
                   "which a value given here replaces)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--num-envs", type=int, default=24)
    g.add_argument("--steps-per-update", type=int, default=640)
    g.add_argument("--lr", type=float, default=1e-3)
    g.add_argument("--lr-final", type=float, default=None, metavar="LR",
                   help="decay the step size linearly from --lr at step 0 to LR at "
                   "--total-steps (default: constant --lr)")
    g.add_argument("--gamma", type=float, default=0.9)
    g.add_argument("--alpha", type=float, default=0.01, help="entropy temperature")
    g.add_argument("--speed-entropy-weight", type=float, default=1.0, metavar="W",
                   help="weight of the speed component in the entropy MEPPO maximises, in "
                   "[0, 1] (default 1; below 1 the entropy drag that keeps the speed below "
                   "v_pref is weaker, heading and target keep theirs)")
    g.add_argument("--uncentered-entropy-bonus", action="store_true",
                   help="MEPPO's reward bonus alpha * H exactly as Eq. 17 (default: centred on "
                   "the rollout's mean H, so that it is no living cost a collision escapes)")
    g.add_argument("--auto-alpha", action="store_true", help="tune alpha to --target-entropy")
    g.add_argument("--target-entropy", type=float, default=-2.0)
    g.add_argument("--near-obstacle-weight", type=float, default=0.0, metavar="W",
                   help="count a step whose nearest obstacle is within --near-obstacle-gap "
                   "1 + W times in the update's means, so that rare obstacle encounters weigh "
                   "more (default 0: every step once)")
    g.add_argument("--near-obstacle-gap", type=float, default=0.2, metavar="M",
                   help="surface gap [m] below which a step is near an obstacle")
    g.add_argument("--teacher-weight", type=float, default=0.0, metavar="W",
                   help="safety teacher: where the deterministic command heads into an "
                   "obstacle the robot sees (straight lines at current velocities), pull the "
                   "policy's mean towards policies.safety_filter's safer command with this "
                   "weight (default 0: MEPPO alone)")
    g.add_argument("--teacher-horizon", type=int, default=8, metavar="STEPS",
                   help="steps the safety teacher looks ahead (1-32)")
    g.add_argument("--teacher-robots", choices=ROBOT_CHOICES, default="none",
                   help="other robots the safety teacher avoids besides the obstacles: none, "
                   "the robots parked on their targets, or all (moving ones at their current "
                   "velocity) (default: %(default)s)")
    g.add_argument("--teacher-margin", type=float, default=0.0, metavar="M",
                   help="surface gap [m] the safety teacher keeps from what it avoids, room "
                   "for the network's imitation error (default 0)")
    g.add_argument("--teacher-prediction", choices=PREDICTIONS, default="constant",
                   help="how the safety teacher predicts the obstacles: straight on at their "
                   "current velocity, or their true future (privileged labels; the network "
                   "still sees only its observation) (default: %(default)s)")
    g.add_argument("--teacher-until", choices=UNTIL_CHOICES, default="horizon",
                   help="the safety teacher holds each command's line for the whole horizon, "
                   "or only until it brings the robot onto a free target (default: "
                   "%(default)s)")
    g.add_argument("--teacher-grid", default="5x9", metavar="SxT",
                   help="the safety teacher's candidates: S speeds from 0 to v_pref by T "
                   "(odd) heading changes across the turn limit; a finer grid labels nearly "
                   "the smallest safe change of the command (default: %(default)s)")
    g.add_argument("--teacher-side", choices=SIDES, default="nearest",
                   help="which of the teacher's safest candidates it labels with: the nearest "
                   "to the robot's own command, or the nearest of those passing behind the "
                   "first obstacle it would touch (right of one coming head-on); trained "
                   "with behind, run G75 broke (0.826 at 12 robots) (default: %(default)s)")
    g.add_argument("--teacher-mirror", action="store_true",
                   help="with --teacher-weight: the teacher's term also takes every labelled "
                   "step in the mirrored world (left and right swapped in each robot's frame, "
                   "the label's heading change negated), the two averaged; one more forward "
                   "pass over those steps")
    g.add_argument("--teacher-space", choices=TEACHER_SPACES, default="raw",
                   help="where the teacher's squared distance is taken: raw (pre-squash u) "
                   "or command (tanh u: a label on the squash's edge, such as full speed, "
                   "costs what the command differs) (default: %(default)s)")
    g.add_argument("--teacher-components", choices=TEACHER_COMPONENTS, default="both",
                   help="with --teacher-weight: which parts of the command the teacher's term "
                   "pulls towards its label: both, speed only, or the heading change only "
                   "(offline, the network takes in the teacher's speeds but not its heading "
                   "changes: tools/teacher_error.py; yet on the speed only run G74 did worse, "
                   "0.933 against 0.946) (default: %(default)s)")
    g.add_argument("--teacher-envs", type=int, default=0, metavar="K",
                   help="with --teacher-weight: K of each worker's envs run the deterministic "
                   "policy, the one that is executed, and give only the teacher's labels of "
                   "the states it visits, not PPO samples (default 0)")
    g.add_argument("--gap-weight", type=float, default=0.0, metavar="W",
                   help="predicted-gap term: where the deterministic command, held straight "
                   "on, would come within --gap-margin of an obstacle the robot sees (held "
                   "at its velocity) within --gap-horizon steps, push the policy's mean "
                   "along the gradient of that gap, with this weight (policies.gap_loss; "
                   "default 0: off)")
    g.add_argument("--gap-horizon", type=int, default=12, metavar="STEPS",
                   help="steps the predicted-gap term looks ahead (1-32) (default: %(default)s)")
    g.add_argument("--gap-margin", type=float, default=0.05, metavar="M",
                   help="surface gap [m] below which the predicted-gap term charges a command "
                   "(default: %(default)s)")
    g.add_argument("--gap-robots", choices=ROBOT_CHOICES, default="parked",
                   help="other robots the predicted-gap term avoids besides the obstacles "
                   "(default: %(default)s)")
    g.add_argument("--gap-until", choices=UNTIL_CHOICES, default="horizon",
                   help="the predicted-gap term holds the command's line for the whole "
                   "horizon, or only until it brings the robot onto a free target, where it "
                   "parks out of the obstacles' reach (default: %(default)s)")
    g.add_argument("--gap-reduce", choices=GAP_REDUCE_CHOICES, default="sum",
                   help="with --gap-weight: a command's charge is the sum of its shortfalls "
                   "below the margin over every row it comes too near, or only the largest "
                   "(max), so that a crowd in view cannot outweigh the pull to the target. "
                   "Measured: the timeouts at 20 robots stay (runs G84, G85) "
                   "(default: %(default)s)")
    g.add_argument("--gap-decay", choices=GAP_DECAY_CHOICES, default="none",
                   help="with --gap-weight: weigh a predicted contact alike over the whole "
                   "horizon (none), or from 1 one step ahead down to 1/horizon at its end "
                   "(linear), so that a crossing the robot could still avoid later weighs "
                   "less. Measured: run G86 (shipped as hrmr-navi-scal-v10) kept the gain at "
                   "12 robots with no timeouts; its repeat G87 timed out "
                   "(default: %(default)s)")
    g.add_argument("--gap-max-robots", type=int, default=0, metavar="N",
                   help="with --gap-weight: the term only in updates whose rollout has at most "
                   "N robots (a curriculum's smaller stages); 0: in every update. At 18-20 "
                   "robots the term's robots time out, and with 16 (run G78) they still did "
                   "(default: %(default)s)")
    g.add_argument("--epochs", type=int, default=4)
    g.add_argument("--minibatches", type=int, default=4)
    g.add_argument(
        "--curriculum",
        default=None,
        help='JSON [[from_step, robots, obstacles], ...], e.g. "[[0,1,0],[200000,3,3]]"',
    )
    g.add_argument(
        "--out", type=Path, default=None, help="checkpoint (default: --resume or runs/policy.pt)"
    )
    g.add_argument("--log", type=Path, default=None, help="CSV log (default: OUT.csv)")
    g.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                   help="also write the CSV's columns as TensorBoard scalars to DIR "
                   "(`tensorboard --logdir DIR`)")
    g.add_argument("--resume", type=Path, default=None, help="continue this checkpoint exactly")
    g.add_argument(
        "--init-from", type=Path, default=None,
        help="start from this checkpoint's weights (fine-tuning, e.g. a 3-robot policy for 5 "
        "robots); its model config must match the flags",
    )
    g.add_argument("--checkpoint-every", type=float, default=180.0, help="seconds")
    g.add_argument(
        "--snapshot-every", type=int, default=0, metavar="UPDATES",
        help="also keep OUT_u<update>.pt every this many updates, to pick one afterwards on a "
        "validation seed (0 = none; with --resume, given, it replaces the checkpoint's)",
    )
    g.add_argument("--threads", type=int, default=1,
                   help="torch threads, as in every subcommand (1: the model's small batched "
                   "ops gain little from more; 0: every core)")
    g.add_argument(
        "--workers", type=int, default=1,
        help="data-parallel training processes on this machine, each stepping num-envs / W "
        "environments; gradients are summed, so an update is that of one process over all "
        "of them (use one per core, with --threads 1; also applies with --resume)",
    )
    g.add_argument(
        "--update-chunk", type=int, default=480, metavar="ENV_STEPS",
        help="env-steps per forward/backward pass of the update, gradients accumulated over a "
        "minibatch: speed only, the update is the same (0 = whole minibatch; also applies "
        "with --resume)",
    )
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=_handler)


def _model_config(args: argparse.Namespace):
    from policies.config import ModelConfig

    hops = args.hops if args.hops is not None else (0 if args.model == "lstm" else 2)
    return ModelConfig(
        architecture={"non-hierar": "hrmr"}.get(args.model, args.model),
        gcn_layers=args.gcn_layers,
        hops=hops,
        hierarchical=args.model != "non-hierar",
        intents=args.intents,
        obstacle_closing=args.obstacle_closing,
        clearance=args.clearance,
        clearance_gain=args.clearance_gain,
        own_intent=args.own_intent,
        last_turn=args.last_turn,
        speed_headroom=args.speed_headroom,
        max_observed=args.max_observed,
        max_targets=args.max_targets,
    )


def _curriculum(text: str | None) -> list:
    """--curriculum's JSON, checked: [[from_step, robots, obstacles], ...]."""
    if not text:
        return []
    try:
        stages = json.loads(text)
    except json.JSONDecodeError as err:
        raise CommandError(f"--curriculum: not JSON ({err.msg} at character {err.pos}); "
                           'expected e.g. "[[0,1,0],[80000,2,1]]"') from None
    ok = isinstance(stages, list) and all(
        isinstance(st, list) and len(st) == 3 and all(isinstance(x, int) for x in st)
        and st[0] >= 0 and st[1] >= 1 and st[2] >= 0 for st in stages)
    if not ok:
        raise CommandError("--curriculum: expected a list of [from_step >= 0, robots >= 1, "
                           f"obstacles >= 0] integer triples, got {text}")
    return stages


@contextlib.contextmanager
def _other_workers(trainer, world: int, threads: int):
    """Workers 1..W-1 in their own processes, started from this trainer's state, joined to
    this process (worker 0) for the duration; ended whatever happens."""
    if world == 1:
        yield
        return
    import multiprocessing
    import tempfile

    from policies.distributed import free_port, join, leave
    from policies.trainer import run_worker

    port = free_port()
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        start = Path(tmp) / "start.pt"
        trainer.save(start)
        procs = [context.Process(target=run_worker, args=(rank, world, port, str(start), threads),
                                 daemon=True) for rank in range(1, world)]
        for proc in procs:
            proc.start()
        try:
            workers = join(0, world, port)
            try:
                yield
            finally:
                leave(workers)
        finally:
            for proc in procs:  # done with the same update as this one, or cut off by it
                proc.join(timeout=10)
                if proc.is_alive():
                    proc.terminate()
                    proc.join(timeout=10)


def _handler(args: argparse.Namespace) -> int:
    import torch

    from policies.checkpoint import CheckpointError
    from policies.config import MEPPOConfig, RunConfig
    from policies.trainer import Trainer
    from sim_node.config import ConfigError, scenario_from_args

    threads = threads_flag(args.threads)
    torch.set_num_threads(threads)
    if args.total_steps is not None and args.total_steps < 1:
        raise CommandError(f"--total-steps must be >= 1, got {args.total_steps}")
    if args.update_chunk < 0:
        raise CommandError(f"--update-chunk must be >= 0, got {args.update_chunk}")
    if not (args.teacher_weight >= 0 and math.isfinite(args.teacher_weight)):
        raise CommandError(f"--teacher-weight must be a number >= 0, got {args.teacher_weight}")
    from policies.safety_filter import MAX_HORIZON, parse_grid

    if not 1 <= args.teacher_horizon <= MAX_HORIZON:
        raise CommandError(f"--teacher-horizon must be 1 to {MAX_HORIZON} steps, got "
                           f"{args.teacher_horizon}")
    try:
        parse_grid(args.teacher_grid)
    except ValueError as error:
        raise CommandError(f"--teacher-grid: {error}") from None
    if args.workers < 1:
        raise CommandError(f"--workers must be >= 1, got {args.workers}")
    from policies.distributed import Workers

    workers = Workers(0, args.workers)
    if args.out is None:
        args.out = args.resume or Path("runs/policy.pt")
    log = args.log or args.out.with_suffix(".csv")
    try:
        if args.resume is not None:
            # --snapshot-every given on resume replaces the checkpoint's (0: keep it)
            # and so does --total-steps (not given: the run's own budget and step-size schedule)
            overrides = {"snapshot_every": args.snapshot_every} if args.snapshot_every else {}
            if args.total_steps is not None:
                overrides["total_steps"] = args.total_steps
            trainer = Trainer.from_checkpoint(
                args.resume, threads=threads, update_chunk=args.update_chunk, workers=workers,
                **overrides,
            )
        else:
            curriculum = _curriculum(args.curriculum)
            trainer = Trainer(
                scenario_from_args(args),
                _model_config(args),
                MEPPOConfig(
                    algo=args.algo,
                    learning_rate=args.lr,
                    lr_final=args.lr_final,
                    gamma=args.gamma,
                    alpha=args.alpha,
                    speed_entropy_weight=args.speed_entropy_weight,
                    near_obstacle_weight=args.near_obstacle_weight,
                    near_obstacle_gap=args.near_obstacle_gap,
                    teacher_weight=args.teacher_weight,
                    teacher_horizon=args.teacher_horizon,
                    teacher_robots=args.teacher_robots,
                    teacher_envs=args.teacher_envs,
                    teacher_margin=args.teacher_margin,
                    teacher_prediction=args.teacher_prediction,
                    teacher_space=args.teacher_space,
                    teacher_components=args.teacher_components,
                    teacher_until=args.teacher_until,
                    teacher_grid=args.teacher_grid,
                    teacher_side=args.teacher_side,
                    teacher_mirror=args.teacher_mirror,
                    gap_weight=args.gap_weight,
                    gap_horizon=args.gap_horizon,
                    gap_margin=args.gap_margin,
                    gap_robots=args.gap_robots,
                    gap_until=args.gap_until,
                    gap_reduce=args.gap_reduce,
                    gap_decay=args.gap_decay,
                    gap_max_robots=args.gap_max_robots,
                    auto_alpha=args.auto_alpha,
                    center_entropy_bonus=not args.uncentered_entropy_bonus,
                    target_entropy=args.target_entropy,
                    epochs=args.epochs,
                    minibatches=args.minibatches,
                ),
                RunConfig(
                    num_envs=args.num_envs,
                    steps_per_update=args.steps_per_update,
                    total_steps=RunConfig.total_steps if args.total_steps is None
                    else args.total_steps,
                    seed=args.seed,
                    threads=threads,
                    checkpoint_every_s=args.checkpoint_every,
                    curriculum=curriculum,
                    snapshot_every=args.snapshot_every,
                    update_chunk=args.update_chunk,
                ),
                workers=workers,
            )
        if args.init_from is not None:
            if args.resume is not None:
                raise CommandError("--init-from and --resume exclude each other")
            from policies.checkpoint import (
                file_sha256,
                load_checkpoint,
                load_model_state,
                regain_clearance_columns,
                source_clearance_gain,
                widen_input_columns,
            )

            source = load_checkpoint(args.init_from)
            state = source["model"]
            mc = trainer.model_config
            if mc.intents or mc.obstacle_closing or mc.clearance or mc.last_turn:
                # an older policy learns to read the new columns, starting from zero weights
                state = widen_input_columns(state, trainer.model)
            if mc.clearance:
                state = regain_clearance_columns(
                    state, source_clearance_gain(source), mc.clearance_gain)
            load_model_state(args.init_from, trainer.model, state)
            from dataclasses import replace

            trainer.run_config = replace(trainer.run_config,
                                         init_from_sha256=file_sha256(args.init_from))
            print(f"initialised from the weights of {args.init_from}", flush=True)
    except (CheckpointError, ConfigError, ValueError) as exc:
        raise CommandError(str(exc)) from exc
    sc = trainer.scenario
    workers = f" x {args.workers} workers" if args.workers > 1 else ""
    print(
        f"training {trainer.model_config.model_name} ({trainer.meppo_config.algo}) on "
        f"{sc.scenario}: {sc.num_robots} robots, {sc.n_obstacles} obstacles, "
        f"{trainer.run_config.num_envs} envs x {trainer.run_config.steps_per_update} steps, "
        f"{threads} threads{workers}; from step {trainer.global_step}; checkpoint {args.out}, "
        f"log {log}",
        flush=True,
    )
    stop: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        with _other_workers(trainer, args.workers, threads):
            rows = trainer.run(out=args.out, log_csv=log, progress=not args.no_progress,
                               stop_requested=lambda: bool(stop), tensorboard=args.tensorboard)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stop:
        print(f"stopped (SIGTERM) after update {trainer.update_index}, {trainer.global_step} "
              f"steps; wrote {args.out}; continue with --resume {args.out}", flush=True)
        return 0
    if rows:
        last = rows[-1]
        print(
            f"done: {trainer.global_step} steps, {trainer.wall_s:.0f} s training; last update: "
            f"success {last['success_rate']:.3f}, mean episode reward "
            f"{last['mean_episode_reward']:.3f}; wrote {args.out}"
        )
    return 0
