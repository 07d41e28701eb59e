"""The success no policy can exceed on a seeded evaluation set (issue 10: is 1.0 reachable?).

    .venv/bin/python tools/oracle_ceiling.py --robots N [--episodes 500] [--seed 123] [--cell 0.01]

Moving obstacles never see the robots, so their whole motion is known before an episode starts
(`rollout_obstacles`).  An oracle that knows it can plan in space-time: for each robot, the set
of positions it can occupy at step t without having touched an obstacle at any step so far is
the set at t - 1, widened by one step of travel (v_pref dt, in any direction), minus the
positions an obstacle covers at t.  A robot can end its episode safely at a target it reaches
(parked robots are never hit by obstacles), so an episode can be won only if the robots can be
matched to distinct targets that each reaches alive within the step limit.

Every relaxation makes this an upper bound: motion is holonomic (the unicycle's moves are a
subset), robots ignore one another, and the grid is conservative (a cell counts as free, and a
move as possible, if any point of the cell could be: distances are relaxed by the half
diagonal of a cell).  So an episode the oracle cannot win is lost by every policy, and
1 - (those episodes) / (all) bounds every row of Table II from above.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from policies.controller import load_controller  # noqa: E402
from sim_node.config import ScenarioConfig  # noqa: E402
from sim_node.episodes import rollout_obstacles, sample_episode  # noqa: E402
from sim_node.evaluate import evaluate  # noqa: E402
from sim_node.orca_baseline import OrcaController  # noqa: E402

MARGIN = 0.5
"""how far outside the arena the grid reaches [m] (robots are not walled in)"""


class SpaceTimeGrid:
    """The arena on a grid of `cell`-sized squares, and one episode's free cells per step."""

    def __init__(self, cfg: ScenarioConfig, cell: float):
        self.cfg, self.cell = cfg, cell
        half = cfg.arena_size / 2 + MARGIN
        centres = np.arange(-half + cell / 2, half, cell)
        self.x, self.y = np.meshgrid(centres, centres, indexing="xy")
        self.slack = cell * math.sqrt(2) / 2
        reach = cfg.v_pref * cfg.dt + 2 * self.slack
        self.reach_cells = reach / cell
        self.margin = int(math.ceil(self.reach_cells))
        """cells around the alive ones that one step can reach"""

    def index(self, p: np.ndarray) -> tuple[int, int]:
        col = int(np.argmin(np.abs(self.x[0] - p[0])))
        row = int(np.argmin(np.abs(self.y[:, 0] - p[1])))
        return row, col

    def near(self, p: np.ndarray, radius: float) -> np.ndarray:
        return np.hypot(self.x - p[0], self.y - p[1]) < radius + self.slack

    def free(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Cells where a robot touches none of the discs (centres (K, 2), radii (K,)); each
        disc only reaches the cells of its bounding square."""
        ok = np.ones(self.x.shape, dtype=bool)
        origin, r = self.x[0, 0], self.cfg.robot_radius
        for (cx, cy), ro in zip(centres, radii, strict=True):
            reach = r + ro - self.slack
            c0, r0 = np.clip(np.floor((np.array([cx, cy]) - reach - origin) / self.cell), 0, None)
            c1, r1 = np.clip(np.ceil((np.array([cx, cy]) + reach - origin) / self.cell) + 1, 0,
                             None)
            rows, cols = slice(int(r0), int(r1)), slice(int(c0), int(c1))
            ok[rows, cols] &= np.hypot(self.x[rows, cols] - cx,
                                       self.y[rows, cols] - cy) >= reach
        return ok

    def widen(self, alive: np.ndarray) -> np.ndarray:
        """Every cell one step of travel from an alive cell, computed on the alive cells'
        bounding box only (an exact Euclidean distance transform there)."""
        rows, cols = np.nonzero(alive.any(axis=1))[0], np.nonzero(alive.any(axis=0))[0]
        k = self.margin
        r0, r1 = max(rows[0] - k, 0), min(rows[-1] + k + 1, alive.shape[0])
        c0, c1 = max(cols[0] - k, 0), min(cols[-1] + k + 1, alive.shape[1])
        out = np.zeros_like(alive)
        out[r0:r1, c0:c1] = distance_transform_edt(~alive[r0:r1, c0:c1]) <= self.reach_cells
        return out


def episode_is_winnable(grid: SpaceTimeGrid, cfg: ScenarioConfig, episode: int,
                        seed: int) -> bool:
    spec = sample_episode(cfg, seed, episode)
    return winnable(earliest_arrivals(grid, cfg, spec, rollout_obstacles(cfg, spec)[0]))


def earliest_arrivals(grid: SpaceTimeGrid, cfg: ScenarioConfig, spec,
                      traj: np.ndarray) -> np.ndarray:
    """(N, T): the first step at which robot i can stand on target j having touched no
    obstacle (inf where it never can within the step limit); `traj` (steps + 1, M, 2) are the
    moving obstacles' positions."""
    free_at: dict[int, np.ndarray] = {}

    def free(t: int) -> np.ndarray:
        if t not in free_at:
            centres = np.concatenate([traj[t], spec.static_pos])
            radii = np.concatenate([spec.obstacle_radius, spec.static_radius])
            free_at[t] = grid.free(centres, radii)
        return free_at[t]

    goals = [grid.near(g, cfg.d_min) for g in spec.targets]
    arrive = np.full((cfg.num_robots, len(goals)), np.inf)
    for i, start in enumerate(spec.robot_start):
        alive = np.zeros(grid.x.shape, dtype=bool)
        alive[grid.index(start)] = True
        for t in range(1, cfg.max_steps + 1):
            alive = grid.widen(alive) & free(t)
            if not alive.any():
                break
            for j, goal in enumerate(goals):
                if math.isinf(arrive[i, j]) and (alive & goal).any():
                    arrive[i, j] = t
            if np.isfinite(arrive[i]).all():
                break
    return arrive


def winnable(arrive: np.ndarray) -> bool:
    """A matching of robots to distinct targets that each reaches alive."""
    cost = np.where(np.isfinite(arrive), 0.0, 1.0)
    rows, cols = linear_sum_assignment(cost)
    return bool(cost[rows, cols].sum() == 0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, required=True, help="N robots")
    parser.add_argument("--obstacles", type=int, default=None,
                        help="M moving obstacles (default: M = N, as in Tables II and V; "
                             "Table VI's scalability scenario has 10)")
    parser.add_argument("--scenario", default="square_crossing",
                        help="built-in scenario (square_crossing = Table II, hybrid = Table V)")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=123)
    parser.add_argument("--cell", type=float, default=0.01, help="grid cell side [m]")
    parser.add_argument("--policy", help="also evaluate this checkpoint (or `orca`) on the same "
                        "episodes and split its failures into winnable and lost-for-all")
    args = parser.parse_args()
    if not 0 < args.cell <= 0.05:
        parser.error(f"--cell must be in (0, 0.05] m, got {args.cell}")
    obstacles = args.robots if args.obstacles is None else args.obstacles
    cfg = ScenarioConfig.builtin(args.scenario).replace(
        num_robots=args.robots, num_obstacles=obstacles)
    grid = SpaceTimeGrid(cfg, args.cell)
    lost = [k for k in tqdm(range(args.episodes), desc=f"N = {args.robots}", leave=False)
            if not episode_is_winnable(grid, cfg, k, args.seed)]
    ceiling = 1 - len(lost) / args.episodes
    print(f"{args.scenario}, N = {args.robots}, M = {obstacles}, seed {args.seed}: {len(lost)} of "
          f"{args.episodes} episodes cannot be won by any policy (cell {args.cell} m): "
          f"success <= {ceiling:.3f}")
    if lost:
        print("  episodes: " + " ".join(map(str, lost)))
    if args.policy:
        torch.set_num_threads(1)
        controller = (OrcaController(cfg.robot_orca) if args.policy == "orca"
                      else load_controller(args.policy))
        records = evaluate(controller, cfg, args.episodes, args.seed).records
        failed = [r["episode_id"] for r in records if r["outcome"] != "success"]
        beyond = sorted(set(failed) & set(lost))
        print(f"  {args.policy}: {len(failed)} failures, {len(beyond)} of them in episodes no "
              f"policy can win; its success {1 - len(failed) / args.episodes:.3f} against the "
              f"ceiling {ceiling:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
