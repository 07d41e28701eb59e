"""Where a policy's extra time goes (issue 10: extra time within ORCA's + 1 s).

    .venv/bin/python tools/extra_time.py POLICY.pt --robots N [--episodes 200] [--seed 777]

Over the successful seeded evaluation episodes (deterministic actions, M = N obstacles,
square_crossing) each robot's extra time, arrival time T minus straight distance S to the
target it claimed over v_pref, is split exactly into
- driving below v_pref: T - L / v_pref, with L the length of the path it drove;
- a longer path than the straight line: (L - S) / v_pref, of which the part driven while it
  was heading for another target than the one it claimed ("switches") is shown apart.
`orca` as POLICY runs the ORCA baseline instead, for the same split of its rows.

Then the team's side: when its last robot arrives (the episode's end, and so how long the
obstacles have to hit someone), the mean arrival of each rank (first to last), and for the
last quarter of the arrivals how far the target each claimed was against the nearest target
at its start: a far claim there is the target choice, not the driving, making the team late.
And the races: how many target switches left a target that another robot then claimed, and in
how many of those that robot was the nearer one when the switch came.
"""

from __future__ import annotations

import numpy as np
from analysis_setup import policy_parser, scenario_and_controller

from sim_node.env import BatchedNavEnv


def split_extra_time(controller, cfg, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Per robot (episodes, N) arrays of the seeded episodes: `extra`, its parts `slow` and
    `detour`, `elsewhere` (m driven heading for another target than the one claimed),
    `switches`, `straight`, `path`, `arrival`, `slow_steps`; `ok` (episodes,) marks the
    successful ones, where `extra` is what the env's own extra time averages."""
    B, N, v = episodes, cfg.num_robots, cfg.v_pref
    env = BatchedNavEnv(cfg, B, seed, auto_reset=False)
    obs = env.reset(seed, episode_ids=np.arange(B))
    controller.reset(env)
    start = env.pos.copy()
    path = np.zeros((B, N))
    slow_steps = np.zeros((B, N))
    selected_log, moved_log, pos_log = [], [], []
    while env.running.any():
        speed, turn, target = controller.act(env, obs)
        active = env.active.copy()
        before = env.pos.copy()
        pos_log.append(before)
        obs = env.step(speed, turn, target).obs
        moved = np.linalg.norm(env.pos - before, axis=-1) * active
        path += moved
        slow_steps += active & (np.asarray(speed) < 0.5 * v)
        selected_log.append(np.where(active, env.selected, -1))
        moved_log.append(moved)
    claim = env.robot_claim
    straight = np.linalg.norm(env.targets[np.arange(B)[:, None], claim] - start, axis=-1)
    nearest = np.linalg.norm(env.targets[:, None, :, :] - start[:, :, None, :], axis=-1).min(-1)
    arrival = env.arrival_step * cfg.dt
    sel, mov = np.stack(selected_log), np.stack(moved_log)  # (steps, B, N)
    switched = (sel[1:] != sel[:-1]) & (sel[1:] >= 0) & (sel[:-1] >= 0)  # (steps - 1, B, N)
    return {
        "ok": env.outcome == 1,
        "extra": arrival - straight / v,
        "slow": arrival - path / v,
        "detour": (path - straight) / v,
        "elsewhere": (mov * ((sel >= 0) & (sel != claim[None]))).sum(0),
        "switches": switched.sum(0),
        "straight": straight, "path": path, "arrival": arrival, "slow_steps": slow_steps,
        "nearest": nearest,
        **lost_races(sel, switched, np.stack(pos_log), env.targets, env.claimed_by,
                     (cfg.detection_range, cfg.comm_range)),
    }


def lost_races(sel: np.ndarray, switched: np.ndarray, pos: np.ndarray, targets: np.ndarray,
               claimed_by: np.ndarray, ranges: tuple[float, float] = (1.0, 1.5),
               ) -> dict[str, np.ndarray]:
    """Per robot (B, N): `left_lost`, its switches away from a target that another robot
    then claimed, and `left_lost_nearer`, those where that robot was nearer the target than
    it at the switch (sel, pos: (steps, B, N) selections and positions at each decision;
    switched (steps - 1, B, N): a switch between decision t and t + 1; claimed_by (B, T) the
    episode's claims).

    And what the robot could have known when it set out for that target (the first decision
    of the run of equal selections that the switch ended): `lost_seen`, the winner had
    announced it (its previous command) from within the detection range (ranges[0]) and was
    nearer it: the choice was made against what the robot saw; `lost_heard`, the same from
    beyond the detection range but within the radio range (ranges[1]): what intents heard
    over the radio would have told it."""
    steps = np.arange(sel.shape[0])[:, None, None]
    change = np.ones(sel.shape, dtype=bool)
    change[1:] = sel[1:] != sel[:-1]
    run_start = np.maximum.accumulate(np.where(change, steps, 0), axis=0)
    t, b, i = np.nonzero(switched)
    left = sel[t, b, i]
    winner = claimed_by[b, left]
    lost = (winner >= 0) & (winner != i)
    t, b, i, left, winner = t[lost], b[lost], i[lost], left[lost], winner[lost]
    goal = targets[b, left]
    nearer = (np.linalg.norm(pos[t + 1, b, winner] - goal, axis=-1)
              < np.linalg.norm(pos[t + 1, b, i] - goal, axis=-1))
    s0 = run_start[t, b, i]
    announced = (s0 > 0) & (sel[np.maximum(s0 - 1, 0), b, winner] == left)
    apart = np.linalg.norm(pos[s0, b, winner] - pos[s0, b, i], axis=-1)
    known = announced & (np.linalg.norm(pos[s0, b, winner] - goal, axis=-1)
                         < np.linalg.norm(pos[s0, b, i] - goal, axis=-1))
    seen = known & (apart <= ranges[0])
    heard = known & (apart > ranges[0]) & (apart <= ranges[1])
    counts = {}
    for name, where in (("left_lost", slice(None)), ("left_lost_nearer", nearer),
                        ("lost_seen", seen), ("lost_heard", heard)):
        counts[name] = np.zeros(sel.shape[1:], dtype=np.int64)
        np.add.at(counts[name], (b[where], i[where]), 1)
    return counts


def main() -> int:
    args = policy_parser(__doc__, episodes=200, safety_filter=True).parse_args()
    cfg, controller = scenario_and_controller(args)
    split = split_extra_time(controller, cfg, args.episodes, args.seed)
    ok, v = split["ok"], cfg.v_pref
    if not ok.any():
        print("no successful episode")
        return 1
    s = {k: a[ok].ravel() for k, a in split.items() if k != "ok"}
    print(f"{args.policy}, N = {args.robots}, {int(ok.sum())} of {args.episodes} episodes "
          f"successful (seed {args.seed}); per robot, mean over the successful episodes:")
    print(f"  extra time {s['extra'].mean():.2f} s = below v_pref {s['slow'].mean():.2f} s"
          f" + longer path {s['detour'].mean():.2f} s"
          f" (of which heading elsewhere {(s['elsewhere'] / v).mean():.2f} s)")
    print(f"  straight {s['straight'].mean():.2f} m, driven {s['path'].mean():.2f} m; mean speed "
          f"{(s['path'] / np.maximum(s['arrival'], 1e-9)).mean() / v:.3f} v_pref; steps below "
          f"0.5 v_pref {s['slow_steps'].mean():.1f}; target switches "
          f"{s['switches'].mean():.2f} (robots with any: {(s['switches'] > 0).mean():.2f})")
    # the episode's extra time is the mean over its robots: how it is spread over episodes
    per_episode = split["extra"][ok].mean(axis=1)
    print(f"  episode extra time percentiles 50/90/99: "
          f"{np.percentile(per_episode, (50, 90, 99)).round(2)}")
    for line in team_lines(split):
        print(line)
    return 0


def team_lines(split: dict[str, np.ndarray]) -> list[str]:
    """The team's makespan over the successful episodes (see the module docstring)."""
    ok = split["ok"]
    arrival = split["arrival"][ok]
    last = arrival.max(axis=1)
    order = np.argsort(arrival, axis=1, kind="stable")
    by_rank = np.take_along_axis(arrival, order, axis=1).mean(axis=0)
    late = order[:, -max(1, arrival.shape[1] // 4):]
    straight = np.take_along_axis(split["straight"][ok], late, axis=1)
    nearest = np.take_along_axis(split["nearest"][ok], late, axis=1)
    last_robot = order[:, -1:]

    def of_last(key: str) -> float:
        return float(np.take_along_axis(split[key][ok], last_robot, axis=1).mean())

    switches = split["switches"][ok].sum()
    lost = split["left_lost"][ok].sum()
    nearer = split["left_lost_nearer"][ok].sum()
    seen, heard = split["lost_seen"][ok].sum(), split["lost_heard"][ok].sum()
    return [
        f"  target switches: {switches}, of them {lost} away from a target another robot then "
        f"claimed ({lost / max(switches, 1):.0%}); in {nearer} of those "
        f"({nearer / max(lost, 1):.0%}) that robot was nearer the target at the switch",
        f"  when it set out for the target it lost, the winner, nearer, had announced it from "
        f"within the detection range in {seen} ({seen / max(lost, 1):.0%}), from within the "
        f"radio range only in {heard} ({heard / max(lost, 1):.0%})",
        f"  team: last arrival {last.mean():.2f} s mean (percentiles 50/90: "
        f"{np.percentile(last, (50, 90)).round(2)}); mean arrival by rank, first to last: "
        f"{' '.join(f'{a:.1f}' for a in by_rank)} s",
        f"  the last {late.shape[1]} of each episode: target claimed {straight.mean():.2f} m "
        f"from the start, nearest target at the start {nearest.mean():.2f} m",
        f"  the last robot of each episode: extra time {of_last('extra'):.2f} s = below v_pref "
        f"{of_last('slow'):.2f} s + longer path {of_last('detour'):.2f} s; driven heading "
        f"elsewhere {of_last('elsewhere'):.2f} m; {of_last('switches'):.2f} target switches; "
        f"{of_last('slow_steps'):.1f} steps below 0.5 v_pref",
    ]


if __name__ == "__main__":
    raise SystemExit(main())
