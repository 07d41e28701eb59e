"""Episode generation: seeded start/target placement and the RVO2 motion of the obstacles.

Episode k of seed S is a pure function of (config, S, k): `sample_episode` draws it from
`np.random.default_rng([S, k])`.  Moving obstacles never see robots (SPEC 3), so their
trajectory is computed ahead by stepping RVO2 (`ObstacleStepper`, a few dozen steps at a time as
the episode reaches them; `rollout_obstacles` runs it to the step limit); the batched step then
only indexes it.  `obstacle_pref_velocity` is the one rule that drives them: the test that
checks RVO2 equivalence steps pyrvo itself with the same rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_node.config import ConfigError, Gaussian, ScenarioConfig

NUM_OBSTACLE_GOALS = 32
"""goals drawn per obstacle; an obstacle cycles through them (index modulo this)"""
STATIC_POLYGON_SIDES = 8
"""static circles enter RVO2 as circumscribed regular polygons with this many sides"""
_MAX_TRIES = 2000
_GOAL_SIDES = np.where(np.arange(NUM_OBSTACLE_GOALS) % 2 == 0, -1.0, 1.0)
"""an obstacle's goals alternate between the halves: the other half first"""


@dataclass
class EpisodeSpec:
    """Everything random about one episode (world frame, m, rad, s)."""

    seed: int
    episode_id: int
    robot_start: np.ndarray  # (N, 2)
    robot_theta: np.ndarray  # (N,) initial heading
    targets: np.ndarray  # (T, 2)
    obstacle_start: np.ndarray  # (M, 2)
    obstacle_goals: np.ndarray  # (M, NUM_OBSTACLE_GOALS, 2)
    obstacle_radius: np.ndarray  # (M,)
    obstacle_v_pref: np.ndarray  # (M,)
    obstacle_neighbor_dist: np.ndarray  # (M,)
    obstacle_time_horizon: np.ndarray  # (M,)
    obstacle_time_horizon_obst: np.ndarray  # (M,)
    static_pos: np.ndarray  # (S, 2)
    static_radius: np.ndarray  # (S,)


def _gauss(rng: np.random.Generator, g: Gaussian, n: int) -> np.ndarray:
    return np.clip(rng.normal(g.mean, g.std, size=n), g.low, g.high)


class _Taken:
    """Points placed so far with the distance each must be kept at, as arrays: the
    rejection test is one vectorised comparison (the per-point Python loop was most of an
    episode draw at 20 robots)."""

    def __init__(self, capacity: int):
        self.points = np.zeros((max(capacity, 1), 2))
        self.dist = np.zeros(max(capacity, 1))
        self.n = 0

    def append(self, p: np.ndarray, d: float) -> None:
        self.points[self.n] = p
        self.dist[self.n] = d
        self.n += 1

    def clear_of(self, p: np.ndarray) -> bool:
        n = self.n
        if n == 0:
            return True
        q = self.points[:n]
        return bool(np.all(np.hypot(p[0] - q[:, 0], p[1] - q[:, 1]) >= self.dist[:n]))


class _Placer:
    """Rejection sampling of points with a minimum distance to earlier points.

    Every draw takes the generator's numbers in the same order as it always has, so that
    episode k of seed S stays the same episode (tests/test_sim_core.py holds a digest of
    them)."""

    def __init__(self, config: ScenarioConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.half = config.arena_size / 2

    def clip(self, p: np.ndarray, radius: float) -> np.ndarray:
        return np.clip(p, -self.half + radius, self.half - radius)

    def noise(self) -> np.ndarray:
        a = self.config.perturbation
        return self.rng.uniform(-a, a, size=2)

    def square_side(self, side: float) -> np.ndarray:
        """A point in the half of the square with x of sign `side`."""
        L = self.config.arena_size
        return np.array([self.rng.random() * L / 2 * side, (self.rng.random() - 0.5) * L])

    def square_sides(self, sides: np.ndarray) -> np.ndarray:
        """`square_side` for each of `sides` (K,), in order: the same numbers, one draw."""
        L = self.config.arena_size
        u = self.rng.random(2 * len(sides)).reshape(-1, 2)
        return np.stack([u[:, 0] * L / 2 * sides, (u[:, 1] - 0.5) * L], axis=-1)

    def pick(self, draw, taken: _Taken, radius: float, what: str):
        for _ in range(_MAX_TRIES):
            p = self.clip(draw(), radius)
            if taken.clear_of(p):
                return p
        raise ConfigError(
            f"min_separation: could not place {what} {self.config.min_separation} m apart "
            f"after {_MAX_TRIES} tries (too many agents for the arena?)"
        )

    def pick_pair(self, draw, starts: _Taken, goals: _Taken, radius: float, what: str):
        """A (start, goal) pair drawn together, each clear of the earlier starts / goals."""
        for _ in range(_MAX_TRIES):
            p, g = draw()
            p, g = self.clip(p, radius), self.clip(g, radius)
            if starts.clear_of(p) and goals.clear_of(g):
                return p, g
        raise ConfigError(
            f"min_separation: could not place {what} {self.config.min_separation} m apart "
            f"after {_MAX_TRIES} tries (too many agents for the arena?)"
        )


def sample_episode(config: ScenarioConfig, seed: int, episode_id: int) -> EpisodeSpec:
    """Draw episode `episode_id` of `seed`: the same whatever the batch it is part of."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(episode_id)])
    N, M, S = config.num_robots, config.n_obstacles, config.num_static_obstacles
    sep = config.min_separation
    placer = _Placer(config, rng)
    radius_o = _gauss(rng, config.obstacle_radius, M)
    orca = config.obstacle_orca
    v_pref = _gauss(rng, orca.v_pref, M)
    neighbor_dist = _gauss(rng, orca.neighbor_dist, M)
    time_horizon = _gauss(rng, orca.time_horizon, M)
    time_horizon_obst = _gauss(rng, orca.time_horizon_obst, M)

    starts = _Taken(S + N + M)  # (point, required distance to it)
    goals = _Taken(S + 2 * N)
    static_r = config.static_radius
    static_pos = np.zeros((S, 2))
    for k in range(S):
        p = placer.pick(
            lambda: rng.uniform(-placer.half / 2, placer.half / 2, size=2),
            starts, static_r, "static obstacles",
        )
        static_pos[k] = p
        starts.append(p, static_r + sep)
        goals.append(p, static_r + sep)

    circle = config.layout == "circle"
    R = config.circle_radius

    def circle_point() -> np.ndarray:
        a = rng.uniform(0, 2 * math.pi)
        return np.array([R * math.cos(a), R * math.sin(a)])

    robot_start = np.zeros((N, 2))
    targets = np.zeros((N, 2))
    for i in range(N):
        if circle:

            def draw():
                c = circle_point()
                return c + placer.noise(), -c + placer.noise()
        else:

            def draw():
                side = 1.0 if rng.random() < 0.5 else -1.0
                return (placer.square_side(side) + placer.noise(),
                        placer.square_side(-side) + placer.noise())

        p, g = placer.pick_pair(draw, starts, goals, config.robot_radius, "robots and targets")
        robot_start[i], targets[i] = p, g
        starts.append(p, sep)
        goals.append(g, sep)
        goals.append(p, sep)  # no target on a robot's start
    robot_theta = np.arctan2(targets[:, 1] - robot_start[:, 1], targets[:, 0] - robot_start[:, 0])

    obstacle_start = np.zeros((M, 2))
    obstacle_goals = np.zeros((M, NUM_OBSTACLE_GOALS, 2))
    for j in range(M):
        r = radius_o[j]
        need = max(sep, config.robot_radius + r + 0.05)
        if circle:
            p = placer.pick(lambda: circle_point() + placer.noise(), starts, r, "obstacle starts")
            a = config.perturbation
            noise = rng.uniform(-a, a, size=(NUM_OBSTACLE_GOALS, 2))  # as K noise() calls
            obstacle_goals[j] = placer.clip(_GOAL_SIDES[:, None] * p + noise, r)
        else:
            side = 1.0 if rng.random() < 0.5 else -1.0
            p = placer.pick(lambda side=side: placer.square_side(side) + placer.noise(), starts,
                            r, "obstacle starts")
            obstacle_goals[j] = placer.clip(placer.square_sides(_GOAL_SIDES * side), r)
        obstacle_start[j] = p
        starts.append(p, need)

    return EpisodeSpec(
        seed=int(seed),
        episode_id=int(episode_id),
        robot_start=robot_start,
        robot_theta=robot_theta,
        targets=targets,
        obstacle_start=obstacle_start,
        obstacle_goals=obstacle_goals,
        obstacle_radius=radius_o,
        obstacle_v_pref=v_pref,
        obstacle_neighbor_dist=neighbor_dist,
        obstacle_time_horizon=time_horizon,
        obstacle_time_horizon_obst=time_horizon_obst,
        static_pos=static_pos,
        static_radius=np.full(S, static_r),
    )


def static_polygon(center: np.ndarray, radius: float) -> list[tuple[float, float]]:
    """Counter-clockwise regular polygon circumscribing the circle (RVO2 obstacle)."""
    rr = radius / math.cos(math.pi / STATIC_POLYGON_SIDES)
    return [
        (
            float(center[0] + rr * math.cos(2 * math.pi * k / STATIC_POLYGON_SIDES)),
            float(center[1] + rr * math.sin(2 * math.pi * k / STATIC_POLYGON_SIDES)),
        )
        for k in range(STATIC_POLYGON_SIDES)
    ]


def obstacle_pref_velocity(
    pos: tuple[float, float], goal: tuple[float, float], v_pref: float, dt: float
) -> tuple[float, float]:
    """Preferred velocity of an obstacle: towards its goal at v_pref, not overshooting."""
    dx, dy = goal[0] - pos[0], goal[1] - pos[1]
    d = math.hypot(dx, dy)
    if d <= 1e-9:
        return (0.0, 0.0)
    speed = min(v_pref, d / dt)
    return (dx / d * speed, dy / d * speed)


def make_obstacle_simulator(config: ScenarioConfig, spec: EpisodeSpec):
    """An RVO2 simulator holding this episode's moving obstacles (agents 0..M-1) and static
    obstacles (polygons)."""
    import pyrvo

    sim = pyrvo.RVOSimulator()
    sim.set_time_step(config.dt)
    for j in range(len(spec.obstacle_start)):
        sim.add_agent(
            (float(spec.obstacle_start[j, 0]), float(spec.obstacle_start[j, 1])),
            float(spec.obstacle_neighbor_dist[j]),
            int(config.obstacle_orca.max_neighbors),
            float(spec.obstacle_time_horizon[j]),
            float(spec.obstacle_time_horizon_obst[j]),
            float(spec.obstacle_radius[j]),
            float(spec.obstacle_v_pref[j]),
            (0.0, 0.0),
        )
    for k in range(len(spec.static_pos)):
        sim.add_obstacle(static_polygon(spec.static_pos[k], float(spec.static_radius[k])))
    if len(spec.static_pos):
        sim.process_obstacles()
    return sim


class ObstacleStepper:
    """One episode's moving obstacles, stepped through RVO2 on demand.

    Why on demand: an episode ends on success or collision long before the step limit (at
    5 robots in about a quarter of it), and stepping RVO2 for all `max_steps` at reset was a
    quarter of a training rollout.  The simulator object persists between calls, so rows
    computed in pieces are exactly those of one run (`rollout_obstacles`).
    """

    def __init__(self, config: ScenarioConfig, spec: EpisodeSpec) -> None:
        self.num_moving = len(spec.obstacle_start)
        self.max_steps = config.max_steps
        self.rows_done = 0
        """rows 0..rows_done of the trajectory are computed"""
        self._sim = make_obstacle_simulator(config, spec) if self.num_moving else None
        self._tol = config.obstacle_orca.goal_tolerance
        self._dt = config.dt
        self._goal_idx = [0] * self.num_moving
        self._goals = spec.obstacle_goals.tolist()
        self._v_pref = spec.obstacle_v_pref.tolist()
        # RVO2 stores float32: start from the positions it holds, not from the float64 draw
        sim = self._sim
        self._current = [(sim.get_agent_position(j).x, sim.get_agent_position(j).y)
                         for j in range(self.num_moving)]
        self.start = (np.asarray(self._current, dtype=float).reshape(self.num_moving, 2)
                      if self.num_moving else spec.obstacle_start.astype(float))

    def fill(self, pos: np.ndarray, vel: np.ndarray, upto: int) -> None:
        """Compute rows rows_done + 1 .. min(upto, max_steps) into pos, vel (L + 1, M, 2).

        Row t is the state after t steps.  Each step: an obstacle closer than
        `goal_tolerance` to its goal moves on to the next goal, takes the preferred velocity
        of `obstacle_pref_velocity`, then RVO2 does one step.
        """
        upto = min(upto, self.max_steps)
        if self.num_moving == 0:
            self.rows_done = max(self.rows_done, upto)
            return
        sim, goals, goal_idx, current = self._sim, self._goals, self._goal_idx, self._current
        for t in range(self.rows_done + 1, upto + 1):
            for j in range(self.num_moving):
                g = goals[j][goal_idx[j] % NUM_OBSTACLE_GOALS]
                if math.hypot(g[0] - current[j][0], g[1] - current[j][1]) < self._tol:
                    goal_idx[j] += 1
                    g = goals[j][goal_idx[j] % NUM_OBSTACLE_GOALS]
                sim.set_agent_pref_velocity(
                    j, obstacle_pref_velocity(current[j], g, self._v_pref[j], self._dt))
            sim.do_step()
            for j in range(self.num_moving):
                p = sim.get_agent_position(j)
                v = sim.get_agent_velocity(j)
                current[j] = (p.x, p.y)
                pos[t, j, 0], pos[t, j, 1] = p.x, p.y
                vel[t, j, 0], vel[t, j, 1] = v.x, v.y
        self.rows_done = max(self.rows_done, upto)


def rollout_obstacles(config: ScenarioConfig, spec: EpisodeSpec) -> tuple[np.ndarray, np.ndarray]:
    """Step RVO2 for the whole episode: positions and velocities (max_steps + 1, M, 2).

    Row t is the state after t steps (row 0: start, zero velocity); see `ObstacleStepper`.
    """
    M, L = len(spec.obstacle_start), config.max_steps
    pos = np.zeros((L + 1, M, 2))
    vel = np.zeros((L + 1, M, 2))
    stepper = ObstacleStepper(config, spec)
    pos[:] = stepper.start[None]
    stepper.fill(pos, vel, L)
    return pos, vel
