"""A reactive check of each robot's command against the moving obstacles it sees.

Why it exists (issue 11): scal-v7's Table VI failures are almost all robot-obstacle hits, and
no change of reward, data or optimiser moved them.  This check asks whether they could have
been avoided by a robot knowing only what the policy observes: the obstacles within detection
range and their current velocities.  A command is unsafe when the straight line it starts
(new heading and speed held for `horizon` steps) comes within `margin` of an obstacle that
moves straight on at its current velocity; an unsafe command is replaced by the command of a
fixed grid of speeds and heading changes that stays clear the longest, nearest the original
velocity among those.  The other robots in range can be avoided too (`ROBOT_CHOICES`).
`tools/reactive_shield.py` measures it in front of a policy; `hrmr eval` and the ROS robot node
(`hrmr launch --safety-filter`) run a policy behind it; the trainer uses it as a teacher
(`MEPPOConfig.teacher_weight`).

Pure numpy on the batched simulator's arrays: (B, N) robots, (B, M) obstacles; or on one
robot's observation (`filter_observed_command`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_GRID = (5, 9)
"""(speeds, heading changes) of the candidate grid: speeds evenly from 0 to v_pref, heading
changes evenly from -max_turn to +max_turn (15 degree steps at 60 degrees).  Every measurement
before the grid became an option (`parse_grid`) used this one."""
MAX_GRID = 65
"""the most grid points along either axis: the candidates are checked over every step of the
horizon against every obstacle, so their count multiplies the filter's work"""
MAX_HORIZON = 32
"""the longest look-ahead [steps]: the obstacle rows the simulator computes ahead of the
current step (`sim_node.env.OBSTACLE_ROWS_AHEAD`, which the true-path variant reads)"""
ROBOT_CHOICES = ("none", "parked", "all")
"""which other robots the check avoids besides the obstacles: none; the robots parked on
their targets (static discs); or also every moving robot, taken to keep its current velocity.
Why: a robot steered away from an obstacle by the obstacle-only check can drive into a robot
parked on its target (run G20).  On seed 777 "all" did best in front of scal-v8 (0.990 at 20
robots against 0.950 with "parked" and 0.930 for the policy alone; `tools/reactive_shield.py`)."""


SIDES = ("nearest", "behind")
"""how the filter picks among the commands that stay clear the longest: the one nearest the
robot's own command, or the nearest of those that turn towards where the first obstacle the
own command would touch comes from (behind it; to the right where it comes head-on).  Why
"behind": the nearest safe command passes an obstacle on whichever side the policy's command
already leans to, so from nearly the same observation it turns left or right, a label the
network does not take in (`tools/teacher_error.py --fit-steps`); a side read off the
obstacle's motion is the same for the same encounter.  As the teacher's labels it carried over
offline and broke the policy in training (run G75, `MEPPOConfig.teacher_side`)."""


PREDICTIONS = ("constant", "true")
"""how the obstacles ahead are predicted: straight on at their current velocity (what a robot
observes), or along their true future (`filter_env_commands(true_paths=True)`)"""


def check_robots(robots: str) -> None:
    if robots not in ROBOT_CHOICES:
        raise ValueError(f"robots must be one of {ROBOT_CHOICES}, got {robots!r}")


@dataclass(frozen=True)
class Kinematics:
    """What the check needs of the scenario."""

    robot_radius: float
    v_pref: float
    max_turn: float
    dt: float
    detection_range: float
    goal_distance: float = 0.0
    """d_min: a robot this close to a free target claims it and stands (`until_arrival`)"""

    @classmethod
    def of(cls, config) -> Kinematics:
        return cls(config.robot_radius, config.v_pref, config.max_turn, config.dt,
                   config.detection_range, config.d_min)


def constant_velocity_paths(opos: np.ndarray, ovel: np.ndarray, dt: float,
                            horizon: int) -> np.ndarray:
    """(B, H, M, 2): each obstacle 1..H steps ahead if it keeps its current velocity."""
    steps = np.arange(1, horizon + 1) * dt
    return opos[:, None] + ovel[:, None] * steps[None, :, None, None]


def parse_grid(text: str) -> tuple[int, int]:
    """"SxT" -> (S, T): S speeds (0 and v_pref among them, so S >= 2) by T heading changes (odd,
    so that straight on is one).  Why a finer grid: the filter's replacement is the candidate
    nearest the robot's own command among the safe ones, so on the default grid it jumps by
    15 degrees and a quarter of v_pref; a finer one gives nearly the smallest change that is
    safe, a label that moves less from one encounter to the next (`tools/teacher_error.py`)."""
    parts = str(text).lower().split("x")
    try:
        speeds, turns = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"a grid is SPEEDSxTURNS, e.g. 5x9, got {text!r}") from None
    if not 2 <= speeds <= MAX_GRID:
        raise ValueError(f"a grid needs 2 to {MAX_GRID} speeds (0 and v_pref included), got "
                         f"{speeds} in {text!r}")
    if not (1 <= turns <= MAX_GRID and turns % 2 == 1):
        raise ValueError(f"a grid needs an odd number of heading changes from 1 to {MAX_GRID} "
                         f"(straight on among them), got {turns} in {text!r}")
    return speeds, turns


def grid_name(grid: tuple[int, int]) -> str:
    return f"{grid[0]}x{grid[1]}"


def candidate_grid(kin: Kinematics, grid: tuple[int, int] = DEFAULT_GRID,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(C,) speeds [m/s] and heading changes [rad]: standing still, and every grid speed
    above 0 with every grid heading change."""
    speeds, turn_steps = grid
    turns = np.linspace(-kin.max_turn, kin.max_turn, turn_steps)
    moving = np.linspace(0.0, 1.0, speeds)[1:] * kin.v_pref
    speed = np.concatenate([[0.0], np.repeat(moving, turn_steps)])
    turn = np.concatenate([[0.0], np.tile(turns, len(moving))])
    return speed, turn


def first_touch(pos: np.ndarray, vel: np.ndarray, paths: np.ndarray, orad: np.ndarray,
                seen: np.ndarray, robot_radius: float, dt: float, margin: float) -> np.ndarray:
    """(B, N, C): the first step 1..H at which a robot at pos (B, N, 2) moving at vel
    (B, N, C, 2) comes within `margin` of a seen (B, N, M) obstacle on `paths` (B, H, M, 2);
    H + 1 where it never does."""
    return _first_below(_gaps(pos, vel, paths, orad, robot_radius, dt), seen, margin)


def _gaps(pos: np.ndarray, vel: np.ndarray, paths: np.ndarray, orad: np.ndarray,
          robot_radius: float, dt: float) -> np.ndarray:
    """(B, N, C, H, M) surface gaps along each command's straight line, steps 1..H."""
    steps = np.arange(1, paths.shape[1] + 1) * dt
    robot = pos[:, :, None, None] + vel[:, :, :, None] * steps[None, None, None, :, None]
    return (np.linalg.norm(robot[:, :, :, :, None] - paths[:, None, None], axis=-1)
            - robot_radius - orad[:, None, None, None])


def beyond_arrival(pos: np.ndarray, vel: np.ndarray, horizon: int, dt: float,
                   targets: np.ndarray, free: np.ndarray, goal_distance: float) -> np.ndarray:
    """(B, N, C, H): the steps 1..H after the first one that finds a robot at pos (B, N, 2)
    moving at vel (B, N, C, 2) within goal_distance of a free (B, T) target (B, T, 2): there
    the env parks it, and hits of parked robots by obstacles do not count, so what its line
    would meet later is never met."""
    steps = np.arange(1, horizon + 1) * dt
    robot = pos[:, :, None, None] + vel[:, :, :, None] * steps[None, None, None, :, None]
    d = np.linalg.norm(robot[..., None, :] - targets[:, None, None, None], axis=-1)
    on = ((d < goal_distance) & free[:, None, None, None]).any(axis=-1)  # (B, N, C, H)
    first = np.where(on.any(axis=-1), on.argmax(axis=-1), horizon)
    return np.arange(horizon) > first[..., None]


def _first_below(gap: np.ndarray, seen: np.ndarray, margin: float) -> np.ndarray:
    horizon = gap.shape[3]
    touch = ((gap < margin) & seen[:, :, None, None, :]).any(axis=-1)  # (B, N, C, H)
    return np.where(touch.any(axis=-1), touch.argmax(axis=-1) + 1, horizon + 1)


def safer_commands(pos: np.ndarray, theta: np.ndarray, active: np.ndarray, speed: np.ndarray,
                   turn: np.ndarray, opos: np.ndarray, paths: np.ndarray, orad: np.ndarray,
                   kin: Kinematics, margin: float = 0.0, considered: np.ndarray | None = None,
                   targets: tuple[np.ndarray, np.ndarray] | None = None,
                   grid: tuple[int, int] = DEFAULT_GRID, side: str = "nearest",
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The commands (speed, turn: (B, N)) with each active robot's unsafe one replaced.

    opos (B, M, 2): the obstacles now (what is within detection range is what a robot sees);
    paths (B, H, M, 2): where they are taken to be 1..H steps ahead; considered (B, N, M):
    which of them each robot may avoid at all (default every one; other robots appended as
    obstacles are not considered by themselves).  Returns the new speed, the new turn and the
    (B, N) mask of replaced commands.  A command is only replaced by one that stays clear for
    longer, so a robot that cannot do better keeps its own.  margin: a command that comes
    within it of an obstacle is unsafe too, and among the commands that avoid contact equally
    long the one that keeps the margin longest is taken.  targets: (positions (B, T, 2), free
    (B, T)) to hold each line only until it brings the robot onto a free target
    (`beyond_arrival`), None to hold it over the whole horizon.  grid: the candidates'
    (speeds, heading changes) (`parse_grid`).  side: which of the longest-clear candidates
    replaces a command (`SIDES`).
    """
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    speed = np.clip(np.asarray(speed, dtype=np.float64), 0.0, kin.v_pref)
    turn = np.clip(np.asarray(turn, dtype=np.float64), -kin.max_turn, kin.max_turn)
    horizon = paths.shape[1]
    replaced = np.zeros(speed.shape, dtype=bool)
    if not active.any() or opos.shape[1] == 0:
        return speed, turn, replaced
    seen = np.linalg.norm(pos[:, :, None] - opos[:, None], axis=-1) < kin.detection_range
    if considered is not None:
        seen &= considered
    own_vel = _velocities(theta, speed, turn)[..., None, :]  # (B, N, 1, 2)

    def clear_for(p, vel, paths_, orad_, seen_, rows):
        # how long a command stays clear: first of contact, then (a tie-break among the
        # equally long) of the margin; so a margin never gives up a command that avoids
        # contact longer, in the tight spots where every candidate enters the margin at once
        gap = _gaps(p, vel, paths_, orad_, kin.robot_radius, kin.dt)
        if targets is not None:
            gap = np.where(beyond_arrival(p, vel, horizon, kin.dt, targets[0][rows],
                                          targets[1][rows], kin.goal_distance)[..., None],
                           np.inf, gap)
        touch = _first_below(gap, seen_, 0.0)
        if margin == 0.0:
            return touch, touch
        near = _first_below(gap, seen_, margin)
        return touch * (horizon + 2) + near, near

    if targets is not None and kin.goal_distance <= 0.0:
        raise ValueError("holding the lines until arrival needs Kinematics.goal_distance > 0")
    own_clear, own_near = clear_for(pos, own_vel, paths, orad, seen, slice(None))
    own_clear, own_near = own_clear[..., 0], own_near[..., 0]
    unsafe = active & (own_near <= horizon)
    if not unsafe.any():
        return speed, turn, replaced
    # the grid only for the unsafe robots (a few in a hundred): each one its own batch row
    b, n = np.nonzero(unsafe)
    grid_speed, grid_turn = candidate_grid(kin, grid)
    grid_vel = _velocities(theta[b, n, None], grid_speed, grid_turn)  # (K, C, 2)
    grid_first = clear_for(pos[b, n, None], grid_vel[:, None], paths[b], orad[b],
                           seen[b, n, None], b)[0][:, 0]
    longest = grid_first.max(axis=-1)
    deviation = np.linalg.norm(grid_vel - own_vel[b, n], axis=-1)
    best = grid_first == longest[:, None]
    if side == "behind":
        toward = _behind_side(pos[b, n], theta[b, n], own_vel[b, n, 0], opos[b], paths[b],
                              orad[b], seen[b, n], kin)
        step = 2.0 * kin.max_turn / max(grid[1] - 1, 1)
        on_side = (grid_turn[None] - turn[b, n][:, None]) * toward[:, None] >= -0.5 * step
        on_side |= (grid_speed == 0.0)[None]  # standing still takes no side
        keep_side = (best & on_side).any(axis=-1)
        best = np.where(keep_side[:, None], best & on_side, best)
    choice = np.argmin(np.where(best, deviation, np.inf), axis=-1)
    better = longest > own_clear[b, n]
    b, n, choice = b[better], n[better], choice[better]
    speed, turn = speed.copy(), turn.copy()
    speed[b, n], turn[b, n], replaced[b, n] = grid_speed[choice], grid_turn[choice], True
    return speed, turn, replaced


def _behind_side(pos: np.ndarray, theta: np.ndarray, vel: np.ndarray, opos: np.ndarray,
                 paths: np.ndarray, orad: np.ndarray, seen: np.ndarray,
                 kin: Kinematics) -> np.ndarray:
    """(K,) +1 (turn left) or -1 (turn right) for K robots at pos (K, 2) moving at vel (K, 2):
    towards where the first obstacle their line touches comes from, i.e. behind it; to the
    right where it moves along the robot's line (less than a third of its speed across)."""
    gap = _gaps(pos[:, None], vel[:, None, None], paths, orad, kin.robot_radius, kin.dt)
    touch = (gap[:, 0, 0] < 0.0) & seen[:, None, :]  # (K, H, M)
    first = np.where(touch.any(axis=1), touch.argmax(axis=1), touch.shape[1])  # (K, M)
    threat = first.argmin(axis=-1)
    rows = np.arange(len(pos))
    ovel = (paths[rows, 0, threat] - opos[rows, threat]) / kin.dt
    across = -np.sin(theta) * ovel[:, 0] + np.cos(theta) * ovel[:, 1]  # > 0: to the left
    crossing = np.abs(across) > np.linalg.norm(ovel, axis=-1) / 3.0
    return np.where(crossing, -np.sign(across), -1.0)


def _velocities(theta: np.ndarray, speed: np.ndarray, turn: np.ndarray) -> np.ndarray:
    """(..., 2) velocity after the heading change `turn` at `speed` (broadcast together)."""
    heading = theta + turn
    return np.asarray(speed)[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


def filter_env_commands(env, speed: np.ndarray, turn: np.ndarray, horizon: int,
                        margin: float = 0.0, true_paths: bool = False, robots: str = "none",
                        until_arrival: bool = False, grid: tuple[int, int] = DEFAULT_GRID,
                        side: str = "nearest",
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`safer_commands` on a `sim_node.env.BatchedNavEnv`'s current state.

    true_paths: take the obstacles' true future (which the simulator knows in advance, since
    obstacles never see the robots) instead of their current velocity: a bound on what better
    prediction could add, not something a robot could do.  robots: which other robots are
    avoided too (`ROBOT_CHOICES`), only those a robot could observe: the parked ones where
    the scenario keeps them as obstacles, the moving ones at their current velocity.
    until_arrival: each line ends where it brings the robot onto a free target
    (`beyond_arrival`).  grid: the candidates (`parse_grid`).  side: `SIDES`.
    """
    check_robots(robots)
    kin = Kinematics.of(env.config)
    opos, ovel, orad = env.obstacle_state()
    if true_paths:
        last = env.obstacle_traj.shape[1] - 1
        rows = np.minimum(env.t[:, None] + np.arange(1, horizon + 1)[None, :], last)
        moving = env.obstacle_traj[np.arange(env.num_envs)[:, None], rows]
        static = np.broadcast_to(opos[:, None, env.num_moving:],
                                 (env.num_envs, horizon, env.num_static, 2))
        paths = np.concatenate([moving, static], axis=2)
    else:
        paths = constant_velocity_paths(opos, ovel, kin.dt, horizon)
    active = env.active & env.running[:, None]
    considered = None
    if robots != "none":
        opos, paths, orad, considered = _with_robots(env, active, opos, paths, orad, kin.dt,
                                                     robots == "all")
    targets = (env.targets, env.claimed_by < 0) if until_arrival else None
    return safer_commands(env.pos, env.theta, active, speed, turn, opos, paths, orad, kin,
                          margin, considered, targets, grid, side)


def _with_robots(env, active: np.ndarray, opos: np.ndarray, paths: np.ndarray,
                 orad: np.ndarray, dt: float, moving: bool,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The obstacles with the other robots appended as discs of the robot radius: parked
    robots (where the scenario keeps them) standing still, and with `moving` the active
    robots at their current velocity.  Returns opos, paths, orad and the (B, N, M + N) mask
    of what each robot considers (never itself, never a robot that has left the arena)."""
    B, N = env.pos.shape[:2]
    horizon = paths.shape[1]
    parked = env.arrived & env.parked_visible
    present = parked | (active if moving else np.zeros_like(active))
    rvel = np.where(active[..., None] & moving, env.vel, 0.0)
    rpaths = constant_velocity_paths(env.pos, rvel, dt, horizon)
    considered = np.concatenate([
        np.ones((B, N, opos.shape[1]), dtype=bool),
        present[:, None, :] & ~np.eye(N, dtype=bool)[None]], axis=-1)
    return (np.concatenate([opos, env.pos], axis=1), np.concatenate([paths, rpaths], axis=2),
            np.concatenate([orad, np.full((B, N), env.config.robot_radius)], axis=1),
            considered)


def filter_observed_command(speed: float, turn: float, ego: dict, kin: Kinematics,
                            obstacles: np.ndarray, robots: np.ndarray, parked: np.ndarray,
                            moving: np.ndarray, horizon: int, robots_choice: str = "none",
                            targets: tuple[np.ndarray, np.ndarray] | None = None,
                            ) -> tuple[float, float, bool]:
    """One robot's command through `safer_commands`, from what its own observation carries
    (the ROS robot node's path; the simulator sent only what is within detection range).

    ego: position (2,), heading; obstacles (n_o, 5) rows [px, py, vx, vy, radius]; robots
    (n_r, 6) rows [px, py, vx, vy, heading, radius] with (n_r,) masks of the parked and the
    moving ones; targets: (positions (n_t, 2), free (n_t,)) to hold the lines only until a
    free target (`kin.goal_distance` > 0), None for the whole horizon.  Returns the speed,
    the turn and whether the command was replaced."""
    check_robots(robots_choice)
    if targets is not None:
        targets = (np.asarray(targets[0], dtype=np.float64).reshape(1, -1, 2),
                   np.asarray(targets[1], dtype=bool).reshape(1, -1))
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 5)
    robots = np.asarray(robots, dtype=np.float64).reshape(-1, 6)
    keep = np.zeros(len(robots), dtype=bool)
    if robots_choice != "none":
        keep = np.asarray(parked, dtype=bool) | (
            np.asarray(moving, dtype=bool) & (robots_choice == "all"))
    still = np.asarray(parked, dtype=bool)[keep]
    rvel = np.where(still[:, None], 0.0, robots[keep, 2:4])
    opos = np.concatenate([obstacles[:, :2], robots[keep, :2]])[None]
    ovel = np.concatenate([obstacles[:, 2:4], rvel])[None]
    orad = np.concatenate([obstacles[:, 4], robots[keep, 5]])[None]
    new_speed, new_turn, replaced = safer_commands(
        np.asarray(ego["position"], dtype=np.float64).reshape(1, 1, 2),
        np.array([[float(ego["heading"])]]), np.ones((1, 1), dtype=bool),
        np.array([[speed]]), np.array([[turn]]), opos,
        constant_velocity_paths(opos, ovel, kin.dt, horizon), orad, kin, targets=targets)
    if not replaced[0, 0]:
        return speed, turn, False
    return float(new_speed[0, 0]), float(new_turn[0, 0]), True


class SafetyFilteredController:
    """Any controller (`act(env, obs)` -> speed, turn, target) with its speeds and heading
    changes passed through `filter_env_commands`; its target choices are kept.

    until_arrival: each line ends where it brings the robot onto a free target, as the
    trainer's teacher does with `--teacher-until arrival`; grid: the candidates
    (`parse_grid`).  Counts the active robot decisions
    it saw and replaced (`decisions`, `replaced`)."""

    def __init__(self, inner, horizon: int, margin: float = 0.0, true_paths: bool = False,
                 robots: str = "none", until_arrival: bool = False,
                 grid: tuple[int, int] = DEFAULT_GRID):
        if not 1 <= horizon <= MAX_HORIZON:
            raise ValueError(f"safety filter horizon must be 1 to {MAX_HORIZON} steps, got "
                             f"{horizon}")
        check_robots(robots)
        self.inner, self.horizon, self.margin, self.true_paths, self.robots = (
            inner, horizon, margin, true_paths, robots)
        self.until_arrival = until_arrival
        self.grid = parse_grid(grid_name(grid))
        self.decisions = self.replaced = 0

    def reset(self, env) -> None:
        self.inner.reset(env)

    def act(self, env, obs):
        speed, turn, target = self.inner.act(env, obs)
        new_speed, new_turn, replaced = filter_env_commands(
            env, speed, turn, self.horizon, self.margin, self.true_paths, self.robots,
            self.until_arrival, self.grid)
        self.decisions += int((env.active & env.running[:, None]).sum())
        self.replaced += int(replaced.sum())
        return (np.where(replaced, new_speed, speed).astype(np.asarray(speed).dtype),
                np.where(replaced, new_turn, turn).astype(np.asarray(turn).dtype), target)
