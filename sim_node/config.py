"""Scenario configuration: one typed dataclass per concern, strict YAML/dict loading, CLI flags.

Every parameter of SPEC section 3 is a field with a default and a one-line docstring.  Loading
is strict: an unknown key is an error naming the key; `validate()` rejects impossible settings
with a message naming the parameter.  Units: m, s, m/s, degrees where the name says `_deg`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """An invalid scenario parameter; the message starts with the parameter's dotted name."""


@dataclass
class Gaussian:
    """A per-entity parameter drawn from N(mean, std) and clipped to [low, high]."""

    mean: float
    std: float = 0.0
    low: float = -math.inf
    high: float = math.inf

    def validate(self, name: str, positive: bool = True) -> None:
        if self.std < 0:
            raise ConfigError(f"{name}.std must be >= 0, got {self.std}")
        if self.low > self.high:
            raise ConfigError(f"{name}.low must be <= {name}.high, got {self.low} > {self.high}")
        if positive and (self.mean <= 0 or self.high <= 0):
            raise ConfigError(f"{name}.mean must be > 0, got {self.mean}")
        if positive and self.low < 0:
            raise ConfigError(f"{name}.low must be >= 0, got {self.low}")
        if not self.low <= self.mean <= self.high:
            raise ConfigError(f"{name}.mean must lie in [low, high], got {self.mean}")


@dataclass
class ObstacleOrcaConfig:
    """ORCA (RVO2) parameters of the moving obstacles, sampled per obstacle (SPEC 3)."""

    v_pref: Gaussian = field(default_factory=lambda: Gaussian(0.2, 0.04, 0.1, 0.3))
    """preferred (and max) speed [m/s]"""
    neighbor_dist: Gaussian = field(default_factory=lambda: Gaussian(1.0, 0.2, 0.3, 2.0))
    """how far an obstacle looks for neighbours [m]"""
    time_horizon: Gaussian = field(default_factory=lambda: Gaussian(1.5, 0.4, 0.5, 3.0))
    """ORCA time horizon against other agents [s]"""
    time_horizon_obst: Gaussian = field(default_factory=lambda: Gaussian(1.5, 0.4, 0.5, 3.0))
    """ORCA time horizon against static obstacles [s]"""
    max_neighbors: int = 10
    """neighbours ORCA considers per obstacle"""
    goal_tolerance: float = 0.05
    """an obstacle closer than this to its goal takes the next goal [m]"""


@dataclass
class RobotOrcaConfig:
    """ORCA (RVO2) parameters of the robots when the `orca` baseline drives them (scalars)."""

    neighbor_dist: float = 1.0
    """how far a robot looks for neighbours [m]"""
    max_neighbors: int = 10
    """neighbours ORCA considers per robot"""
    time_horizon: float = 2.0
    """ORCA time horizon against other agents [s]"""
    time_horizon_obst: float = 1.0
    """ORCA time horizon against static obstacles [s]"""
    safety_margin: float = 0.02
    """added to the robot radius inside ORCA [m]"""


@dataclass
class RewardConfig:
    """Coefficients of Eq. 11-12 (per robot, per step)."""

    arrival: float = 1.0
    """reward for reaching a free target at t = 0"""
    alpha: float = 0.5
    """arrival reward decay: arrival - alpha * t / t_limit"""
    distance_coef: float = 0.01
    """c in -c * d_all (d_all = sum over robots of the distance to their selected target) [1/m]"""
    progress_coef: float = 1.0
    """beta: weight of the decrease of the mean goal distance over the step [1/m]"""
    collision: float = -0.25
    """reward on a robot-robot or robot-obstacle collision"""
    discomfort_dist: float = 0.1
    """d_disc: surface gap to the nearest robot/obstacle below which discomfort applies [m]"""
    discomfort_coef: float = 0.5
    """eta in eta * (gap - d_disc) [1/m]"""
    discomfort_horizon: float = 0.0
    """[s]; above 0 the gap of the discomfort term is the smallest one within this horizon,
    every robot and obstacle moving on at this step's velocity (0: the gap now). The gap now
    says "too close" a step or two before a head-on hit, too late to turn away; the gap
    ahead says it while there is still room."""
    turn_reversal: float = 0.0
    """zeta in -zeta * max(0, -w_t * w_(t-1)) / max_turn^2: a heading change against the one
    of the step before (0: off, the paper's reward). Why: robots that hit obstacles at 12-20
    robots zig-zag before the hit twice as often as near obstacles in general (a turn of 50
    degrees one way, then the other), and drive on at full speed; the deterministic policy,
    which does not observe its last turn, swings between the two ways around.  Measured
    (run G51, zeta 0.2): half the zig-zags, the same success."""
    progress: str = "team"
    """`team`: beta times the decrease of the team-mean goal distance (Eq. 11 as printed, a
    robot's own progress is worth beta / N); `own`: of the robot's own goal distance"""
    target_switch: str = "free"
    """`free`: both ends of a step's progress are measured to the target selected in that
    step, so a robot that changes its target keeps the progress it made towards the old one
    and is paid again towards the new one (progress can be farmed by switching back and
    forth); `charged`: the step's starting distance is to the target selected the step
    before (the nearest target on a robot's first step), so a robot's progress adds up to
    (distance to its nearest target at the start - its final distance) however often it
    switches, and a switch to a farther target costs the difference"""


@dataclass
class ScenarioConfig:
    """One scenario: arena, robots, targets, obstacles, sensing, reward, episode rules."""

    scenario: str = "square_crossing"
    """built-in scenario this config started from (informative)"""
    layout: str = "square"
    """start/goal placement: `square` (cross the square) or `circle` (antipodes on a circle)"""
    arena_size: float = 3.0
    """side of the square arena centred at the origin [m]"""
    dt: float = 0.25
    """time step [s]"""
    max_steps: int = 320
    """episode limit [steps] (t_limit = max_steps * dt)"""
    num_robots: int = 3
    """N robots"""
    num_targets: int | None = None
    """N targets (None = num_robots; must equal num_robots)"""
    num_obstacles: int | None = None
    """M moving obstacles (None = num_robots)"""
    num_static_obstacles: int = 0
    """S static obstacles (circles)"""
    robot_radius: float = 0.1
    """robot radius [m]"""
    v_pref: float = 0.2
    """robots' preferred = maximum speed [m/s]"""
    max_turn_deg: float = 60.0
    """heading-change bound per step [deg] (unicycle)"""
    kinematics: str = "unicycle"
    """`unicycle` (speed, heading change) or `holonomic` (velocity vector: any heading change)"""
    obstacle_radius: Gaussian = field(default_factory=lambda: Gaussian(0.1, 0.02, 0.05, 0.2))
    """moving obstacles' radius distribution [m]"""
    static_obstacle_radius: float | None = None
    """static obstacles' radius (None = twice the moving obstacles' mean radius) [m]"""
    obstacle_orca: ObstacleOrcaConfig = field(default_factory=ObstacleOrcaConfig)
    """ORCA parameter distributions of the moving obstacles"""
    obstacles_see_robots: bool = False
    """whether obstacles react to robots (paper: no; True is not supported by the core yet)"""
    detection_range: float = 1.0
    """d_d: robots and obstacles closer than this (centre to centre) are observed [m]"""
    comm_range: float = 1.5
    """robots closer than this communicate directly [m]"""
    goal_distance: float | None = None
    """d_min: a robot closer than this to a free target claims it (None = robot_radius) [m]"""
    min_separation: float = 0.3
    """minimum centre distance between start positions, and between targets [m]"""
    perturbation: float = 0.05
    """uniform noise of this half-width added to start/target coordinates [m]"""
    circle_radius: float = 1.2
    """radius of the start circle of the `circle` layout [m]"""
    collision_ends_episode: bool = True
    """True: any collision ends the episode (evaluation always); False: the robot is done"""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """reward coefficients (Eq. 11-12)"""
    parked_robots: str = "obstacle"
    """a robot that reached its target stays there: `obstacle` (seen and collidable, the
    realistic reading; the paper is silent) or `removed` (leaves the arena: an ablation)"""
    robot_orca: RobotOrcaConfig = field(default_factory=RobotOrcaConfig)
    """the robots' own ORCA parameters, used only by the `orca` baseline"""

    # ---- derived values ------------------------------------------------------------------
    @property
    def n_targets(self) -> int:
        return self.num_robots if self.num_targets is None else self.num_targets

    @property
    def n_obstacles(self) -> int:
        return self.num_robots if self.num_obstacles is None else self.num_obstacles

    @property
    def d_min(self) -> float:
        return self.robot_radius if self.goal_distance is None else self.goal_distance

    @property
    def static_radius(self) -> float:
        if self.static_obstacle_radius is None:
            return 2.0 * self.obstacle_radius.mean
        return self.static_obstacle_radius

    @property
    def max_turn(self) -> float:
        """heading-change bound [rad]; pi for holonomic kinematics"""
        return math.pi if self.kinematics == "holonomic" else math.radians(self.max_turn_deg)

    @property
    def t_limit(self) -> float:
        return self.max_steps * self.dt

    # ---- loading ---------------------------------------------------------------------------
    @classmethod
    def builtin(cls, name: str) -> ScenarioConfig:
        if name not in BUILTIN_SCENARIOS:
            raise ConfigError(
                f"scenario: unknown scenario {name!r} (choose from {', '.join(BUILTIN_SCENARIOS)})"
            )
        return cls.from_dict(BUILTIN_SCENARIOS[name], base=cls(scenario=name))

    @classmethod
    def from_dict(cls, data: dict[str, Any], base: ScenarioConfig | None = None) -> ScenarioConfig:
        """Build from a (nested) dict.  A `scenario` key picks the built-in base; unknown keys
        are errors naming the key.  The result is validated."""
        data = dict(data or {})
        if base is None:
            base = cls.builtin(data.get("scenario", "square_crossing"))
        config = _apply(base, data, prefix="")
        config.validate()
        return config

    @classmethod
    def from_yaml(cls, path: str | Path, base: ScenarioConfig | None = None) -> ScenarioConfig:
        import yaml

        text = Path(path).read_text()
        data = yaml.safe_load(text) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of scenario parameters")
        return cls.from_dict(data, base=base)

    def replace(self, **changes: Any) -> ScenarioConfig:
        """A validated copy with some top-level fields changed."""
        return ScenarioConfig.from_dict(changes, base=self)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # ---- validation ------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ConfigError naming the first impossible parameter."""
        positive = {
            "arena_size": self.arena_size,
            "dt": self.dt,
            "robot_radius": self.robot_radius,
            "v_pref": self.v_pref,
            "detection_range": self.detection_range,
            "comm_range": self.comm_range,
            "circle_radius": self.circle_radius,
            "obstacle_orca.goal_tolerance": self.obstacle_orca.goal_tolerance,
        }
        for name, value in positive.items():
            if not (isinstance(value, int | float) and value > 0 and math.isfinite(value)):
                raise ConfigError(f"{name} must be a positive number, got {value!r}")
        for name, value in {
            "max_steps": self.max_steps,
            "num_robots": self.num_robots,
            "num_static_obstacles": self.num_static_obstacles,
            "obstacle_orca.max_neighbors": self.obstacle_orca.max_neighbors,
        }.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.num_robots < 1:
            raise ConfigError(f"num_robots must be >= 1, got {self.num_robots}")
        if self.n_targets != self.num_robots:
            raise ConfigError(
                f"num_targets must equal num_robots ({self.num_robots}), got {self.n_targets}"
            )
        if not isinstance(self.n_obstacles, int) or self.n_obstacles < 0:
            raise ConfigError(
                f"num_obstacles must be a non-negative integer, got {self.n_obstacles}"
            )
        if self.layout not in ("square", "circle"):
            raise ConfigError(f"layout must be 'square' or 'circle', got {self.layout!r}")
        if self.kinematics not in ("unicycle", "holonomic"):
            raise ConfigError(
                f"kinematics must be 'unicycle' or 'holonomic', got {self.kinematics!r}"
            )
        if not 0 < self.max_turn_deg <= 180:
            raise ConfigError(f"max_turn_deg must be in (0, 180], got {self.max_turn_deg}")
        if self.obstacles_see_robots:
            raise ConfigError(
                "obstacles_see_robots=True is not supported by the batched core yet "
                "(obstacle motion is precomputed because obstacles ignore robots)"
            )
        self.obstacle_radius.validate("obstacle_radius")
        for name in ("v_pref", "neighbor_dist", "time_horizon", "time_horizon_obst"):
            getattr(self.obstacle_orca, name).validate(f"obstacle_orca.{name}")
        if self.static_obstacle_radius is not None and self.static_obstacle_radius <= 0:
            raise ConfigError(
                f"static_obstacle_radius must be > 0, got {self.static_obstacle_radius}"
            )
        if self.goal_distance is not None and self.goal_distance <= 0:
            raise ConfigError(f"goal_distance must be > 0, got {self.goal_distance}")
        if self.perturbation < 0:
            raise ConfigError(f"perturbation must be >= 0, got {self.perturbation}")
        if self.min_separation < 2 * self.robot_radius:
            raise ConfigError(
                f"min_separation must be >= 2 * robot_radius ({2 * self.robot_radius}), "
                f"got {self.min_separation}"
            )
        if self.layout == "circle" and self.circle_radius + self.perturbation > self.arena_size / 2:
            raise ConfigError(
                f"circle_radius + perturbation must be <= arena_size / 2, got {self.circle_radius}"
            )
        if self.reward.target_switch not in ("free", "charged"):
            raise ConfigError("reward.target_switch must be 'free' or 'charged', got "
                              f"{self.reward.target_switch!r}")
        if self.reward.progress not in ("team", "own"):
            raise ConfigError(
                f"reward.progress must be 'team' or 'own', got {self.reward.progress!r}"
            )
        if self.parked_robots not in ("obstacle", "removed"):
            raise ConfigError(
                f"parked_robots must be 'obstacle' or 'removed', got {self.parked_robots!r}"
            )
        ro = self.robot_orca
        for name in ("neighbor_dist", "time_horizon", "time_horizon_obst"):
            value = getattr(ro, name)
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"robot_orca.{name} must be a positive number, got {value!r}")
        if ro.max_neighbors < 1:
            raise ConfigError(f"robot_orca.max_neighbors must be >= 1, got {ro.max_neighbors}")
        if not (ro.safety_margin >= 0 and math.isfinite(ro.safety_margin)):
            raise ConfigError(
                f"robot_orca.safety_margin must be >= 0, got {ro.safety_margin!r}"
            )
        if self.reward.discomfort_dist < 0:
            raise ConfigError(
                f"reward.discomfort_dist must be >= 0, got {self.reward.discomfort_dist}"
            )
        if not (self.reward.turn_reversal >= 0 and math.isfinite(self.reward.turn_reversal)):
            raise ConfigError(f"reward.turn_reversal must be a number >= 0, got "
                              f"{self.reward.turn_reversal!r}")
        if not (self.reward.discomfort_horizon >= 0
                and math.isfinite(self.reward.discomfort_horizon)):
            raise ConfigError(f"reward.discomfort_horizon must be a number >= 0 [s], got "
                              f"{self.reward.discomfort_horizon!r}")
        # Random sequential placement saturates near 55 % coverage of discs of diameter
        # min_separation; ask for at most 35 % so that rejection sampling stays quick.
        agents = self.num_robots + self.n_obstacles + self.num_static_obstacles
        if self.layout == "square":
            area = self.arena_size**2
        else:
            band = max(self.min_separation, 2 * self.perturbation)
            area = 2 * math.pi * self.circle_radius * band
        capacity = int(0.35 * area / (math.pi * (self.min_separation / 2) ** 2))
        if agents > capacity:
            raise ConfigError(
                f"num_robots: {self.num_robots} robots + {self.n_obstacles} obstacles + "
                f"{self.num_static_obstacles} static do not fit in the arena with "
                f"min_separation {self.min_separation} m (at most about {capacity})"
            )


BUILTIN_SCENARIOS: dict[str, dict[str, Any]] = {
    "square_crossing": {},
    "circle_crossing": {"layout": "circle"},
    "hybrid": {"num_static_obstacles": 2},
    "scalability": {
        "num_robots": 12,
        "num_obstacles": 10,
        "robot_radius": 0.05,
        "obstacle_radius": {"mean": 0.05, "std": 0.01, "low": 0.025, "high": 0.1},
        "arena_size": 3.5,
        "max_steps": 400,
        "min_separation": 0.2,
        # d_min (the paper gives none): 0.1 m, the arrival tolerance of every other scenario.
        # The halved radius (0.05 m) is one step of travel at v_pref, so a robot with a 60
        # degree turn limit can circle a target; 0.1 m is two steps, and half the minimum
        # separation, so two targets' arrival discs never overlap.
        "goal_distance": 0.1,
    },
}


def _apply(obj: Any, data: dict[str, Any], prefix: str) -> Any:
    """A copy of dataclass `obj` with `data` applied recursively; unknown keys are errors."""
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"{name}: unknown parameter (known: {', '.join(fields)})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if isinstance(value, int | float) and isinstance(current, Gaussian):
                value = {"mean": float(value), "std": 0.0, "low": float(value),
                         "high": float(value)}
            if not isinstance(value, dict):
                raise ConfigError(f"{name}: expected a mapping, got {value!r}")
            changes[key] = _apply(current, value, prefix=f"{name}.")
        else:
            changes[key] = _coerce(name, current, fields[key].type, value)
    return dataclasses.replace(obj, **changes)


def _coerce(name: str, current: Any, annotation: Any, value: Any) -> Any:
    optional = "None" in str(annotation)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{name}: must not be null")
    kind = str(annotation).replace(" | None", "")
    try:
        if kind == "bool":
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(value)
                return value.lower() in ("true", "1", "yes")
            return bool(value)
        if kind == "int":
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if kind == "float":
            return float(value)
        if kind == "str":
            return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected {kind}, got {value!r}") from None
    return value


# ---- command line --------------------------------------------------------------------------
_FLAGS: list[tuple[str, str, type, str]] = [
    ("--robots", "num_robots", int, "number of robots N"),
    ("--obstacles", "num_obstacles", int, "number of moving obstacles M (default N)"),
    ("--static-obstacles", "num_static_obstacles", int, "number of static obstacles S"),
    ("--arena-size", "arena_size", float, "side of the square arena [m]"),
    ("--dt", "dt", float, "time step [s]"),
    ("--max-steps", "max_steps", int, "episode limit [steps]"),
    ("--robot-radius", "robot_radius", float, "robot radius [m]"),
    ("--v-pref", "v_pref", float, "robot max speed [m/s]"),
    ("--max-turn-deg", "max_turn_deg", float, "heading-change bound per step [deg]"),
    ("--kinematics", "kinematics", str, "unicycle | holonomic"),
    ("--detection-range", "detection_range", float, "detection range d_d [m]"),
    ("--comm-range", "comm_range", float, "communication range [m]"),
    ("--goal-distance", "goal_distance", float, "goal check distance d_min [m]"),
    ("--min-separation", "min_separation", float, "minimum start/target separation [m]"),
    ("--circle-radius", "circle_radius", float, "start circle radius (circle layout) [m]"),
]


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the scenario flags shared by `hrmr eval` and `hrmr train`.

    Precedence: built-in `--scenario`, then `--scenario-file FILE.yaml`, then the flags, then
    `--set` (the command line over the file over the scenario).
    """
    group = parser.add_argument_group("scenario")
    group.add_argument(
        "--scenario",
        default=None,
        choices=sorted(BUILTIN_SCENARIOS),
        help="built-in scenario (default square_crossing, or the `scenario` key of "
        "--scenario-file)",
    )
    group.add_argument("--scenario-file", type=Path, default=None,
                       help="YAML file of scenario parameters")
    for flag, dest, kind, help_text in _FLAGS:
        group.add_argument(flag, dest=f"scn_{dest}", type=kind, default=None, help=help_text)
    group.add_argument(
        "--obstacles-see-robots", dest="scn_obstacles_see_robots", action="store_const",
        const=True, default=None, help="obstacles react to robots (not supported yet)",
    )
    group.add_argument(
        "--set",
        dest="scn_set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any scenario parameter, dotted for nested ones (e.g. reward.alpha=0.3); repeatable",
    )


def scenario_from_args(args: argparse.Namespace) -> ScenarioConfig:
    """The validated ScenarioConfig described by the flags of `add_scenario_arguments`."""
    import yaml

    data: dict[str, Any] = {}
    path = args.scenario_file
    if path is not None:
        try:
            loaded = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as err:
            raise ConfigError(f"--scenario-file {path}: cannot read it ({err.strerror})") from None
        except yaml.YAMLError:
            raise ConfigError(f"--scenario-file {path}: not valid YAML") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"--scenario-file {path}: expected a mapping of scenario "
                              "parameters")
        data.update(loaded)
    if args.scenario is not None:
        data["scenario"] = args.scenario
    for _, dest, _, _ in _FLAGS:
        value = getattr(args, f"scn_{dest}")
        if value is not None:
            data[dest] = value
    if args.scn_obstacles_see_robots is not None:
        data["obstacles_see_robots"] = True
    merge_overrides(data, set_items_to_dict(args.scn_set))
    return ScenarioConfig.from_dict(data)


def set_items_to_dict(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` items (dotted keys for nested groups, YAML values) as a nested dict."""
    import yaml

    data: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}: {part} is not a group of parameters")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML") from None
    return data


def merge_overrides(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Nested update of `data` by `overrides` (groups merged key by key), in place."""
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            merge_overrides(data[key], value)
        else:
            data[key] = value
    return data
