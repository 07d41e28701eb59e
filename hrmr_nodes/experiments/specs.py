"""What each experiment evaluates: the methods (shipped checkpoints), the scenarios, the seeds.

Evaluation seed 123 (episodes `default_rng([123, k])`) is disjoint from every training seed
(0 for the 3-robot runs, 1 for the 5-robot fine-tunes, 4 for the scalability fine-tune) and
from the validation seed 777 used to pick the 5-robot and the scalability checkpoints.
Nothing is tuned on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from hrmr_nodes.experiments import paper

REPO = Path(__file__).resolve().parents[2]
CHECKPOINTS = REPO / "policies" / "checkpoints"
EVAL_SEED = 123
HALF_SIZE = {  # "the size of the robots and obstacles are reduced to half" (above 5 robots)
    "robot_radius": 0.05,
    "obstacle_radius": {"mean": 0.05, "std": 0.01, "low": 0.025, "high": 0.1},
    "min_separation": 0.2,
}


@dataclass(frozen=True)
class Method:
    """One row of the tables: a shipped checkpoint (or `orca`) and how it was trained."""

    key: str
    label: str
    policy: str
    trained: str
    safety_filter: int = 0
    """steps `policies.safety_filter` looks ahead on every command at execution (0: the
    policy alone)"""
    filter_robots: str = "none"
    """the robots the filter avoids too (`policies.safety_filter.ROBOT_CHOICES`)"""
    filter_until: str = "horizon"
    """the filter's lines: over its whole look-ahead, or until a free target ("arrival")"""

    @property
    def path(self) -> Path | None:
        return None if self.is_orca else CHECKPOINTS / self.policy

    @property
    def is_orca(self) -> bool:
        """`orca` (oracle assignment) or `orca:RULE` (another target-assignment rule)."""
        return self.policy.split(":")[0] == "orca"

    @property
    def orca_assignment(self) -> str:
        return self.policy.partition(":")[2] or "optimal"


METHODS = {m.key: m for m in [
    Method("hrmr", "HRMR-Navi", "hrmr-navi-r3.pt", "3 robots, 3.0M steps"),
    Method("hrmr-1m", "HRMR-Navi, 1M steps", "hrmr-navi-1m-r3.pt", "3 robots, 1.0M steps"),
    Method("hrmr-r5", "HRMR-Navi (5-robot)", "hrmr-navi-r5.pt",
           "3-robot run at 2.35M steps + 215k steps on 5 robots"),
    Method("hrmr-v8", "HRMR-Navi v8 (1-5 robots)", "hrmr-navi-v8.pt",
           "v7 + 922k steps of the same cycle at gamma 0.99 (issue 10)"),
    Method("hrmr-v7", "HRMR-Navi v7 (1-5 robots)", "hrmr-navi-v7.pt",
           "v6 + 998k steps of the same cycle, speed headroom 1.1, gamma 0.98 (issue 10)"),
    Method("hrmr-v6", "HRMR-Navi v6 (1-5 robots)", "hrmr-navi-v6.pt",
           "v5 + 768k steps of the same cycle, target switches charged (issue 10)"),
    Method("hrmr-v5", "HRMR-Navi v5 (1-5 robots)", "hrmr-navi-v5.pt",
           "v4 + 2.0M steps of the same cycle, speed entropy weighted 0 (issue 10)"),
    Method("hrmr-v4", "HRMR-Navi v4 (1-5 robots)", "hrmr-navi-v4.pt",
           "v3 + 768k steps of the same N = 1-5 cycle at lr 1e-4 (issue 10)"),
    Method("hrmr-v3", "HRMR-Navi v3 (1-5 robots)", "hrmr-navi-v3.pt",
           "v2's run A to 2.01M steps + N cycled 1-5 (M = N), one update each (issue 10)"),
    Method("hrmr-v2", "HRMR-Navi v2 (5-robot)", "hrmr-navi-r5-v2.pt",
           "hrmr-navi-r5 + 2.67M steps of issue 10's recipe on 5 robots (collision -1.0 last)"),
    Method("hrmr-scal-v10", "HRMR-Navi scal-v10 (8-20 robots)", "hrmr-navi-scal-v10.pt",
           "scal-v9 + 102k steps with the predicted-gap term, contacts weighed by how soon "
           "(issue 11)"),
    Method("hrmr-scal-v9", "HRMR-Navi scal-v9 (8-20 robots)", "hrmr-navi-scal-v9.pt",
           "scal-v7 + 102k steps with the safety teacher, 12-step horizon, all robots (issue 11)"),
    Method("hrmr-scal-v8", "HRMR-Navi scal-v8 (8-20 robots)", "hrmr-navi-scal-v8.pt",
           "scal-v7 + 102k steps with the safety teacher (--teacher-weight 4; issue 11)"),
    Method("hrmr-scal-v8-filter", "HRMR-Navi scal-v8 + safety filter (all robots)",
           "hrmr-navi-scal-v8.pt", "scal-v8; at execution every command through the safety "
           "filter, 8 steps, all robots (--safety-filter 8 --filter-robots all)",
           safety_filter=8, filter_robots="all"),
    Method("hrmr-scal-v7", "HRMR-Navi scal-v7 (8-20 robots)", "hrmr-navi-scal-v7.pt",
           "scal-v6 + 102k steps with twice the obstacles, step size decayed to 0 (issue 11)"),
    Method("hrmr-scal-v6", "HRMR-Navi scal-v6 (8-20 robots)", "hrmr-navi-scal-v6.pt",
           "scal-v5 + 77k steps, f_o also reads the obstacle encounter (--obstacle-closing)"),
    Method("hrmr-scal-v5", "HRMR-Navi scal-v5 (8-20 robots)", "hrmr-navi-scal-v5.pt",
           "scal-v4 + 307k steps, steps near an obstacle weighted 3x in the update (issue 11)"),
    Method("hrmr-scal-v4", "HRMR-Navi scal-v4 (8-20 robots)", "hrmr-navi-scal-v4.pt",
           "scal-v3 + 230k steps, gamma 0.99, half the stages with 15 obstacles (issue 11)"),
    Method("hrmr-scal-v3", "HRMR-Navi scal-v3 (8-20 robots)", "hrmr-navi-scal-v3.pt",
           "scal-v2 + 77k steps of the same cycle, target switches charged (issue 11)"),
    Method("hrmr-scal-v2", "HRMR-Navi scal-v2 (8-20 robots)", "hrmr-navi-scal-v2.pt",
           "hrmr-navi-v3 + the scalability scenario with N cycled 8, 12, 16, 20 (issue 11)"),
    Method("hrmr-scal", "HRMR-Navi (scalability fine-tune)", "hrmr-navi-scal.pt",
           "hrmr-navi-r5 + 138k steps on the scalability scenario (12 robots)"),
    Method("ppo2", "HRMR-Navi (ppo2)", "hrmr-navi-ppo2-r3.pt", "3 robots, 1.0M steps"),
    Method("non-hierar", "HRMR-Navi (non-hierar)", "hrmr-navi-nonhier-r3.pt",
           "3 robots, 1.0M steps"),
    Method("non-hierar-r5", "HRMR-Navi (non-hierar, 5-robot)", "hrmr-navi-nonhier-r5.pt",
           "1.0M-step 3-robot run + 215k steps on 5 robots"),
    Method("l0", "HRMR-Navi (L = 0)", "hrmr-navi-l0-r3.pt", "3 robots, 1.0M steps"),
    Method("ta", "TA-Policy (ours)", "ta-policy-r3.pt", "3 robots, 1.0M steps"),
    Method("lstm", "GA3C-CADRL (ours)", "ga3c-cadrl-r3.pt", "3 robots, 1.0M steps"),
    Method("orca", "ORCA (oracle assignment)", "orca",
           "not learned (RVO2 + centralised optimal assignment over true positions)"),
    Method("orca-nearest", "ORCA (nearest free target)", "orca:nearest",
           "not learned (RVO2, each robot heads for its nearest free target)"),
]}


@dataclass(frozen=True)
class Column:
    """One evaluation setting: a header and the scenario parameters (ScenarioConfig.from_dict)."""

    header: str
    scenario: dict


@dataclass(frozen=True)
class Table:
    """A results table: methods x columns, with the paper's values per method where it has one."""

    name: str
    title: str
    columns: list[Column]
    methods: list[str]
    episodes: int = 500
    paper_success: dict = field(default_factory=dict)
    paper_extra: dict = field(default_factory=dict)
    figure: str | None = None
    """the figure drawn from this table (`curves` of success and extra time against N)."""


def _square(n: int, scenario: str = "square_crossing", **extra) -> dict:
    params = {"scenario": scenario, "num_robots": n, "num_obstacles": n, **extra}
    if n > 5:
        params.update(HALF_SIZE)
    return params


OURS = ["hrmr-v8", "hrmr-v7", "hrmr-v6", "hrmr-v5", "hrmr-v4", "hrmr-v3", "hrmr-v2", "hrmr",
        "hrmr-r5", "hrmr-scal-v10", "hrmr-scal-v9", "hrmr-scal-v8", "hrmr-scal-v8-filter",
        "hrmr-scal-v7", "hrmr-scal-v6", "hrmr-scal-v5", "hrmr-scal-v4", "hrmr-scal-v3",
        "hrmr-scal-v2", "hrmr-scal"]
"""our HRMR-Navi rows: the text under each table compares each with ORCA and with the paper."""
ALL_METHODS = ["hrmr-v8", "hrmr-v7", "hrmr-v6", "hrmr-v5", "hrmr-v4", "hrmr-v3", "hrmr-v2", "hrmr",
               "hrmr-1m", "hrmr-r5", "ppo2", "non-hierar", "l0", "ta", "lstm", "orca",
               "orca-nearest"]

TABLES = {t.name: t for t in [
    Table(
        "table2", "Table II / Figs. 5-6: square_crossing, M = N moving obstacles",
        [Column(str(n), _square(n)) for n in range(1, 6)], ALL_METHODS,
        paper_success=paper.TABLE2_SUCCESS, paper_extra=paper.TABLE2_EXTRA, figure="fig5_6",
    ),
    Table(
        "table5", "Table V: hybrid scenario, M = N moving + 2 static obstacles",
        [Column(str(n), _square(n, "hybrid")) for n in range(1, 6)], ALL_METHODS,
        paper_success=paper.TABLE5_SUCCESS, paper_extra=paper.TABLE5_EXTRA,
    ),
    Table(
        "table3", "Table III / Fig. 7a: the 3-robot policies on other robot counts (M = N)",
        [Column(f"{lab} = {n}", _square(n)) for lab, n in
         [("N-1", 2), ("N", 3), ("N+1", 4), ("N+2", 5), ("N+3", 6), ("N+4", 7)]],
        ["hrmr", "hrmr-1m", "non-hierar"],
        paper_success=paper.TABLE3_SUCCESS, figure="fig7a",
    ),
    Table(
        "table4", "Table IV / Fig. 7b: the 5-robot policies on other robot counts (M = N)",
        [Column(f"{lab} = {n}", _square(n)) for lab, n in
         [("N-4", 1), ("N-2", 3), ("N-1", 4), ("N", 5), ("N+1", 6), ("N+2", 7), ("N+3", 8)]],
        ["hrmr-v8", "hrmr-v7", "hrmr-v6", "hrmr-v5", "hrmr-v4", "hrmr-v3", "hrmr-v2", "hrmr-r5",
         "non-hierar-r5"],
        paper_success=paper.TABLE4_SUCCESS, figure="fig7b",
    ),
    Table(
        "table6",
        "Table VI: scalability, 10 obstacles, 3.5 m arena, radii halved, d_min 0.1 m, 400 steps",
        [Column(str(n), {"scenario": "scalability", "num_robots": n}) for n in (12, 15, 18, 20)],
        ["hrmr-scal-v10", "hrmr-scal-v9", "hrmr-scal-v8", "hrmr-scal-v8-filter", "hrmr-scal-v7",
         "hrmr-scal-v6", "hrmr-scal-v5", "hrmr-scal-v4", "hrmr-scal-v3", "hrmr-scal-v2",
         "hrmr-scal", "hrmr-r5", "hrmr", "ppo2", "non-hierar", "ta", "lstm", "orca",
         "orca-nearest"],
        episodes=100, paper_success=paper.TABLE6_SUCCESS, paper_extra=paper.TABLE6_EXTRA,
    ),
]}

CURVES = {  # Fig. 4: training logs next to the checkpoints, compared over the common budget
    "hrmr": "hrmr-navi-r3.csv",
    "ppo2": "hrmr-navi-ppo2-r3.csv",
    "non-hierar": "hrmr-navi-nonhier-r3.csv",
    "l0": "hrmr-navi-l0-r3.csv",
    "ta": "ta-policy-r3.csv",
    "lstm": "ga3c-cadrl-r3.csv",
}
CURVE_BUDGET = 1_013_760  # the baselines' budget (66 updates of 24 x 640 steps)
TRAJECTORIES = {  # Figs. 8-9: (method, robots) drawn from episode 0 of the evaluation seed
    "fig8": [("hrmr", 3), ("hrmr-r5", 4), ("hrmr-r5", 5)],
    "fig9": [("l0", 3), ("hrmr-1m", 3)],
}
EXPERIMENTS = [*TABLES, "fig4", "fig8", "fig9"]
