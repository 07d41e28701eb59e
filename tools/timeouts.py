"""What the robots that time an episode out are doing (issue 11: G55's predicted-gap term
turned collisions into timeouts at 18-20 robots, and why was not measured).

    .venv/bin/python tools/timeouts.py POLICY.pt --robots N --scenario scalability \\
        [--episodes 500] [--seed 777] [--last 100] [--safety-filter STEPS] [--trace EPISODE]

Over the seeded evaluation episodes (deterministic actions, as `hrmr eval`), for every robot
still driving when its episode hits the step limit, over its last `--last` steps:
- how far it drove and how far that took it (net), and its mean speed;
- how many of those steps it spent near its selected target (within 0.3 m) and near any
  free target, and how many target switches it made;
- the surface gap to its nearest obstacle (the mean and the smallest) and to the nearest
  robot (parked ones included);
- how many of those steps it spent outside the arena (more than 0.25 m beyond its edge, where
  no target, start or obstacle goal lies).
And for the whole batch: the share of the robot-steps with no other robot still driving (the
last robot of its episode) that were outside the arena, and the same for all the others; and
how straight those last robots head for their selected targets while they drive alone (the
cosine of each step's motion with the direction to the target, averaged over their moving
steps, apart where the nearest obstacle is more than 0.3 m off and nearer), over every
episode and over the timed-out ones, with how long they drove alone.
`--trace EPISODE` also prints, every `--every` steps, where that episode's last robot was, how
far its selected target, its speed and heading change, and the obstacles in its view.
Each such robot is put in one of three kinds: `circling` (drove >= 1 m, net < 30% of it),
`stalled` (drove < 0.5 m), `going` (the rest: still on its way when the time ran out).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from analysis_setup import policy_parser, scenario_and_controller

from sim_node.env import BatchedNavEnv

NEAR_TARGET = 0.3
"""m: a robot this close to a target is about to arrive, whatever holds it"""
OUTSIDE = 0.25
"""m beyond the arena's edge: a robot there has left where every episode is laid out"""


@dataclass
class Trace:
    """(steps, B, N, ...) of a seeded batch of episodes, recorded before each step."""

    pos: np.ndarray
    active: np.ndarray
    selected: np.ndarray
    free: np.ndarray  # (steps, B, T) target unclaimed
    obstacle_gap: np.ndarray  # (steps, B, N) surface gap to the nearest obstacle
    robot_gap: np.ndarray  # (steps, B, N) surface gap to the nearest other robot in the arena
    obstacles_seen: np.ndarray  # (steps, B, N) obstacles within the detection range
    targets: np.ndarray  # (B, T, 2)
    outcome: np.ndarray  # (B,)
    dt: float
    v_pref: float
    half_arena: float

    def outside(self) -> np.ndarray:
        """(steps, B, N): the robot is more than OUTSIDE beyond the arena's edge."""
        return (np.abs(self.pos) > self.half_arena + OUTSIDE).any(axis=-1)


def record(controller, cfg, episodes: int, seed: int) -> Trace:
    env = BatchedNavEnv(cfg, episodes, seed, auto_reset=False)
    obs = env.reset(seed, episode_ids=np.arange(episodes))
    controller.reset(env)
    logs: dict[str, list[np.ndarray]] = {k: [] for k in
                                         ("pos", "active", "selected", "free", "og", "rg",
                                          "seen")}
    r = cfg.robot_radius
    while env.running.any():
        opos, _, orad = env.obstacle_state()
        centre = np.linalg.norm(env.pos[:, :, None] - opos[:, None], axis=-1)
        d_ro = centre - r - orad[:, None]
        d_rr = np.linalg.norm(env.pos[:, :, None] - env.pos[:, None], axis=-1) - 2 * r
        present = env.active | (env.arrived & env.parked_visible)
        d_rr = np.where(present[:, None, :] & ~np.eye(cfg.num_robots, dtype=bool)[None],
                        d_rr, np.inf)
        logs["pos"].append(env.pos.copy())
        logs["active"].append(env.active & env.running[:, None])
        logs["free"].append(env.claimed_by < 0)
        logs["og"].append(d_ro.min(axis=-1, initial=np.inf))
        logs["rg"].append(d_rr.min(axis=-1, initial=np.inf))
        logs["seen"].append((centre < cfg.detection_range).sum(axis=-1))
        speed, turn, target = controller.act(env, obs)
        obs = env.step(speed, turn, target).obs
        logs["selected"].append(env.selected.copy())
    s = {k: np.stack(v) for k, v in logs.items()}
    return Trace(s["pos"], s["active"], s["selected"], s["free"], s["og"], s["rg"], s["seen"],
                 env.targets.copy(), env.outcome.copy(), cfg.dt, cfg.v_pref,
                 cfg.arena_size / 2)


def timed_out_robots(trace: Trace, last: int) -> dict[str, np.ndarray]:
    """One entry per robot still active at the end of a timed-out episode (outcome 3)."""
    rows: dict[str, list[float]] = {k: [] for k in (
        "path", "net", "speed", "near_selected", "near_free", "switches", "obstacle_gap_mean",
        "obstacle_gap_min", "robot_gap_min", "outside")}
    outside = trace.outside()
    for b in np.nonzero(trace.outcome == 3)[0]:
        steps = np.nonzero(trace.active[:, b].any(axis=1))[0]
        end = int(steps[-1]) + 1
        start = max(0, end - last)
        for i in np.nonzero(trace.active[end - 1, b])[0]:
            pos = trace.pos[start:end, b, i]
            path = float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).sum())
            sel = trace.selected[start:end, b, i]
            sel_pos = trace.targets[b, sel]
            d_free = np.linalg.norm(trace.targets[b][None] - pos[:, None], axis=-1)
            d_free = np.where(trace.free[start:end, b], d_free, np.inf).min(axis=1)
            rows["path"].append(path)
            rows["net"].append(float(np.linalg.norm(pos[-1] - pos[0])))
            rows["speed"].append(path / max(len(pos) - 1, 1) / trace.dt / trace.v_pref)
            rows["near_selected"].append(float(
                (np.linalg.norm(pos - sel_pos, axis=-1) < NEAR_TARGET).sum()))
            rows["near_free"].append(float((d_free < NEAR_TARGET).sum()))
            rows["switches"].append(float((sel[1:] != sel[:-1]).sum()))
            og = trace.obstacle_gap[start:end, b, i]
            rows["obstacle_gap_mean"].append(float(og.mean()))
            rows["obstacle_gap_min"].append(float(og.min()))
            rows["robot_gap_min"].append(float(trace.robot_gap[start:end, b, i].min()))
            rows["outside"].append(float(outside[start:end, b, i].sum()))
    return {k: np.asarray(v) for k, v in rows.items()}


def outside_shares(trace: Trace) -> tuple[float, float]:
    """The share of the driving robot-steps outside the arena for the last robot still
    driving in its episode, and for the robot-steps with others driving too."""
    driving = trace.active
    alone = driving & (driving.sum(axis=-1, keepdims=True) == 1)
    crowd = driving & ~alone
    out = trace.outside()
    return (float(out[alone].mean()) if alone.any() else 0.0,
            float(out[crowd].mean()) if crowd.any() else 0.0)


def trace_lines(trace: Trace, episode: int, every: int) -> list[str]:
    """The last robot still driving in `episode`, every `every` steps: step, position,
    outside the arena or not, selected target and its distance, speed and heading change (of
    the step it then drove) and the obstacles in view with the nearest one's gap."""
    driving = np.nonzero(trace.active[:, episode].any(axis=1))[0]
    end = int(driving[-1]) + 1
    i = int(np.nonzero(trace.active[end - 1, episode])[0][0])
    pos = trace.pos[:end, episode, i]
    step = np.diff(pos, axis=0)
    heading = np.arctan2(step[:, 1], step[:, 0])
    turn = np.degrees(np.angle(np.exp(1j * np.diff(heading))))
    outside = trace.outside()[:end, episode, i]
    lines = [f"  episode {episode}, robot {i}: driving until step {end}; outside the arena "
             f"{int(outside.sum())} steps, first at step "
             f"{int(np.argmax(outside)) if outside.any() else '-'}"]
    for t in range(0, end - 2, every):
        sel = trace.selected[t, episode, i]
        d = np.linalg.norm(pos[t] - trace.targets[episode, sel])
        where = " outside" if outside[t] else ""
        lines.append(
            f"  step {t:3d}: at ({pos[t, 0]:+.2f}, {pos[t, 1]:+.2f}){where}"
            f"; target {sel} {d:.2f} m off; speed "
            f"{np.linalg.norm(step[t]) / trace.dt / trace.v_pref:.2f} v_pref, turn "
            f"{turn[t]:+.0f} deg; {int(trace.obstacles_seen[t, episode, i])} obstacles in view, "
            f"nearest gap {trace.obstacle_gap[t, episode, i]:.2f} m")
    return lines


CLEAR = 0.3
"""m: a robot whose nearest obstacle is further than this has nothing in its way to avoid"""


def last_robot_heading(trace: Trace) -> dict[str, np.ndarray]:
    """Per episode whose last robot drove alone for two steps or more: how many steps it did,
    whether the episode timed out, and the mean cosine of its motion with the direction to its
    selected target over its moving steps: all of them, and apart those with the nearest
    obstacle beyond CLEAR and within it (NaN where it had none).  Why: a robot that avoids
    what it sees heads away from its target only near obstacles; one that heads away in the
    clear has lost its pull to the target."""
    rows: dict[str, list[float]] = {k: [] for k in ("steps", "timed_out", "cos", "cos_clear",
                                                    "cos_near")}
    n_driving = trace.active.sum(axis=-1)
    for b in range(trace.active.shape[1]):
        alone = np.nonzero(n_driving[:, b] == 1)[0]
        if len(alone) < 2:
            continue
        t0, t1 = int(alone[0]), int(alone[-1])
        i = int(np.nonzero(trace.active[t0, b])[0][0])
        pos = trace.pos[t0:t1 + 1, b, i]
        to_target = trace.targets[b, trace.selected[t0:t1, b, i]] - pos[:-1]
        motion = np.diff(pos, axis=0)
        moved = np.linalg.norm(motion, axis=-1)
        cos = (to_target * motion).sum(-1) / np.maximum(
            np.linalg.norm(to_target, axis=-1) * moved, 1e-12)
        moving = moved > 1e-3 * trace.v_pref * trace.dt
        clear = trace.obstacle_gap[t0:t1, b, i] > CLEAR

        def mean(where: np.ndarray, cos: np.ndarray = cos) -> float:
            return float(cos[where].mean()) if where.any() else float("nan")

        rows["steps"].append(float(t1 - t0 + 1))
        rows["timed_out"].append(float(trace.outcome[b] == 3))
        rows["cos"].append(mean(moving))
        rows["cos_clear"].append(mean(moving & clear))
        rows["cos_near"].append(mean(moving & ~clear))
    return {k: np.asarray(v) for k, v in rows.items()}


def kinds(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    circling = (rows["path"] >= 1.0) & (rows["net"] < 0.3 * rows["path"])
    stalled = rows["path"] < 0.5
    return {"circling": circling, "stalled": stalled, "going": ~circling & ~stalled}


def main() -> int:
    parser = policy_parser(__doc__, episodes=500, safety_filter=True)
    parser.add_argument("--last", type=int, default=100,
                        help="steps before the end that are summarised (%(default)s)")
    parser.add_argument("--trace", type=int, default=None, metavar="EPISODE",
                        help="also print that episode's last robot, step by step")
    parser.add_argument("--every", type=int, default=25,
                        help="steps between two lines of --trace (%(default)s)")
    args = parser.parse_args()
    if args.last < 2:
        parser.error(f"--last must be >= 2 steps, got {args.last}")
    if args.trace is not None and not 0 <= args.trace < args.episodes:
        parser.error(f"--trace must be an episode index in 0..{args.episodes - 1}, "
                     f"got {args.trace}")
    if args.every < 1:
        parser.error(f"--every must be >= 1 step, got {args.every}")
    cfg, controller = scenario_and_controller(args)
    trace = record(controller, cfg, args.episodes, args.seed)
    out = trace.outcome
    print(f"{args.policy}, {args.scenario}, N = {args.robots}, seed {args.seed}: "
          f"{int((out == 3).sum())} of {args.episodes} episodes timed out "
          f"(success {int((out == 1).sum())}, collision {int((out == 2).sum())})")
    if args.trace is not None:
        print("\n".join(trace_lines(trace, args.trace, args.every)))
    alone, crowd = outside_shares(trace)
    print(f"  robot-steps outside the arena (> {OUTSIDE} m beyond its edge): {alone:.1%} of the "
          f"last robots' (no other robot driving), {crowd:.1%} of the others'")
    heading = last_robot_heading(trace)
    for label, where in (("every episode", np.ones(len(heading["steps"]), bool)),
                         ("timed out", heading["timed_out"] > 0)):
        if where.any():
            h = {k: v[where] for k, v in heading.items()}
            print(f"  last robots driving alone, {label} ({int(where.sum())}): "
                  f"{h['steps'].mean():.1f} steps alone; cosine of their motion with their "
                  f"target's direction {np.nanmean(h['cos']):.2f}, with the nearest obstacle "
                  f"> {CLEAR} m off {np.nanmean(h['cos_clear']):.2f}, nearer "
                  f"{np.nanmean(h['cos_near']):.2f}")
    rows = timed_out_robots(trace, args.last)
    if not len(rows["path"]):
        return 0
    print(f"  {len(rows['path'])} robots still driving at the end; over their last "
          f"{args.last} steps (mean, with the median in brackets):")
    for name, where in kinds(rows).items():
        if not where.any():
            print(f"  {name:9s} 0")
            continue
        r = {k: v[where] for k, v in rows.items()}

        def m(k: str, digits: int = 2, r: dict[str, np.ndarray] = r) -> str:
            return f"{r[k].mean():.{digits}f} ({np.median(r[k]):.{digits}f})"

        print(f"  {name:9s} {int(where.sum()):3d}: drove {m('path')} m, net {m('net')} m, "
              f"speed {m('speed')} v_pref; steps within {NEAR_TARGET} m of its selected target "
              f"{m('near_selected', 0)}, of a free one {m('near_free', 0)}; switches "
              f"{m('switches', 1)}; nearest obstacle gap mean {m('obstacle_gap_mean')} m, "
              f"smallest {m('obstacle_gap_min')} m; nearest robot smallest "
              f"{m('robot_gap_min')} m; outside the arena {m('outside', 0)} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
