"""Typed configuration of the learning side: one dataclass per concern, plain values only.

Every field has a default (the paper's setting where it gives one, Section V-A) and a one-line
docstring.  `to_dict` / `from_dict` round-trip through plain str/int/float/bool/list/dict so
that a checkpoint can hold the configuration and still load with `weights_only=True`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

ARCHITECTURES = ("hrmr", "lstm", "ta")


@dataclass
class ModelConfig:
    """Sizes and ablation switches of the HRMR-Navi network (Section IV-B)."""

    architecture: str = "hrmr"
    """'hrmr' (the paper's model), 'lstm' (GA3C-CADRL-style) or 'ta' (TA-Policy-style)."""
    hidden: int = 128
    """width of every embedding: encoders f_r/f_o, W^l, Q/K/V (V-A: 128)."""
    gcn_layers: int = 2
    """L, residual relational GCN layers per group (Eq. 8); 0 = ablation (masked mean pool)."""
    hops: int = 2
    """K, attention-communication hops between in-range robots; 0 = no communication."""
    hierarchical: bool = True
    """True: one GCN per group + inter-group attention (Eq. 9-10); False: `non-hierar`."""
    speed_headroom: float = 1.0
    """kappa: the speed command is min((tanh u0 + 1) / 2 * kappa, 1) * v_pref
    (`model.to_env_action`).  1 is the plain tanh squash, which reaches v_pref only
    asymptotically; above 1 a finite u0 reaches it (measured on `hrmr-navi-v6`: its speed
    mean sits at 0.96 v_pref in free space, where the tanh's slope is 0.07).  Caveat: the
    speed entropy (`model.squashed_entropy`) is that of the uncapped command, so above 1
    the trainer requires `speed_entropy_weight` 0 (as `hrmr-navi-v7`): else the bonus would
    pay for spread above the cap that changes nothing the robot does."""
    log_std_min: float = -5.0
    """lower clamp of the Gaussian's log standard deviation (pre-squash)."""
    log_std_max: float = 1.0
    """upper clamp of the Gaussian's log standard deviation (pre-squash)."""
    mask_claimed_targets: bool = True
    """the target choice never picks a target flagged as claimed (unless all are)."""
    max_observed: int = 8
    """k: each robot encodes at most its k nearest observed robots and k nearest obstacles
    (the observation's rows are nearest first), so a decision's cost does not grow with the
    crowd; 0 = everything within detection range.  8 by measurement (docs/results.md,
    "Bounded observation"): nothing is cut at 5 robots / 5 obstacles, 0.2% of decisions at
    12/10 (p99: 8 robots in range), 9.6% at 20/10; a 20/10 decision then costs 3.96 MFLOP
    instead of 5.96."""
    max_targets: int = 0
    """k_t: each robot encodes at most k_t target rows, unclaimed before claimed, nearest first
    (`model.nearest_target_rows`); 0 = every target.  The chosen target is still reported as
    its row of the observation.  0 by measurement (docs/results.md, "Benchmarks"): at 20/10,
    k_t = 8 cuts a decision from 2.81 to 2.40 MFLOP but the update ran at 52 against 51
    env-steps/s (the target rows are the large, efficient matmuls), and `hrmr-navi-scal-v5`
    read with k_t = 8 fell from 0.875 to 0.63 success at 20 robots (seed 777, 200 episodes):
    its pooled target encoding carries what it does near obstacles."""
    obstacle_closing: bool = False
    """also feed f_o, per obstacle row, what the robot's own observation says about the
    encounter (`model.obstacle_closing_features`): the relative velocity, the closing speed,
    the time to the closest approach and the surface gaps now and then.  Why: the paper's f_o
    sees one obstacle row alone, without the robot's own velocity, so a head-on encounter
    is told from a passing one only through Eq. 6-8's bilinear relations; at 20 robots the
    failures are such encounters (`tools/obstacle_hits.py`).  A departure from the paper's
    inputs, off by default: the features are functions of the same observation."""
    clearance: bool = False
    """also feed the actor and critic heads, beside h, how soon each of a fan of straight
    commands would touch something (`model.clearance_features`): 9 heading changes at v_pref and a
    stop, against the observed obstacles and, separately, the observed robots, each moving
    straight on at its current velocity.  Why: the safety filter that removes two thirds of
    scal-v9's obstacle hits (`policies.safety_filter`) decides from exactly this, yet the
    network, which sees the same rows, does not learn the rule from the filter's labels:
    fitted to them alone it reproduces the states it was shown but not held-out ones
    (`tools/teacher_error.py --fit-steps`).  A departure from the paper's inputs, off by
    default; the features are functions of the robot's own observation."""
    clearance_gain: float = 1.0
    """the heads read the clearance columns times this.  Why: Adam moves every weight by about
    its step size per step whatever the gradient's scale, so a gain g on a zero-initialised
    input lets its weights move the output g times as fast as the rest of the network moves,
    a way to give a slice of a layer its own step size.  At gain 1 the columns of runs G38
    and G39 reached a mean |w| of 0.0026 and 0.0077 in 32 updates, against 0.050 for the
    columns they sit beside (policies/training/README.md)."""
    last_turn: bool = False
    """read the robot's own heading change of the step before (the `last_turn` ego column).
    Why: the observation turns with the robot, so a policy that cannot see its last turn sees
    the scene swing by it and may answer with the opposite turn; replayed obstacle hits of
    scal-v9 show robots swinging 40-60 degrees one way, then the other, into an obstacle they
    saw coming (policies/training/README.md, "Runs G50-G52"); with it the policy can commit to
    one way round.  A 32-update fine-tune from scal-v9 (G52) did not learn to read it (the
    column's weights stayed near 0)."""
    intents: bool = False
    """read the neighbours' intents (the target each observed robot heads for) on the robot
    and target rows; False: the columns of models trained before intents existed."""
    own_intent: bool = False
    """also read which target the robot itself headed for at its last command (the
    `own_intent` target column).  Why: with `reward.target_switch=charged` a step's reward
    depends on the previous choice, so without it neither the critic nor the target head can
    tell a switch (which costs) from holding course, and the choice flips whenever the
    observation shifts a little; with it the policy can learn to commit (requires intents)."""

    def __post_init__(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise ValueError(
                f"architecture must be one of {ARCHITECTURES}, not {self.architecture!r}"
            )
        if self.architecture == "lstm" and self.hops != 0:
            raise ValueError("the lstm (GA3C-CADRL) baseline has no communication: hops must be 0")
        if self.max_targets < 0:
            raise ValueError(f"max_targets must be >= 0 (0 = all), got {self.max_targets}")
        if self.max_observed < 0:
            raise ValueError(f"max_observed must be >= 0 (0 = all), got {self.max_observed}")
        if self.architecture != "hrmr" and self.obstacle_closing:
            raise ValueError("obstacle_closing applies to the hrmr architecture only")
        if self.architecture != "hrmr" and self.intents:
            raise ValueError("intents apply to the hrmr architecture only")
        if not 1.0 <= self.speed_headroom <= 2.0:
            raise ValueError(f"speed_headroom must be in [1, 2], got {self.speed_headroom}")
        if self.own_intent and not self.intents:
            raise ValueError("own_intent needs intents (it is a column after theirs)")
        if not (math.isfinite(self.clearance_gain) and self.clearance_gain > 0.0):
            raise ValueError(f"clearance_gain must be finite and > 0, got {self.clearance_gain}")
        if self.clearance_gain != 1.0 and not self.clearance:
            raise ValueError("clearance_gain scales the clearance columns: it needs clearance "
                             "(--clearance)")
        if self.architecture != "hrmr" and (not self.hierarchical or self.gcn_layers != 2):
            raise ValueError("hierarchical and gcn_layers apply to the hrmr architecture only")

    @property
    def model_name(self) -> str:
        """The method's name in tables: hrmr, non-hierar, lstm, ta."""
        if self.architecture != "hrmr":
            return self.architecture
        return "hrmr" if self.hierarchical else "non-hierar"


TEACHER_SPACES = ("raw", "command")
"""where the safety teacher's squared distance is taken (`MEPPOConfig.teacher_space`)"""
TEACHER_COMPONENTS = ("both", "speed", "heading")
"""which parts of the command the safety teacher's term pulls (`MEPPOConfig.teacher_components`)"""
UNTIL_CHOICES = ("horizon", "arrival")
"""how far the predicted-gap term and the safety teacher hold a command's line
(MEPPOConfig.gap_until, teacher_until)"""
GAP_REDUCE_CHOICES = ("sum", "max")
"""how the predicted-gap term adds up a command's rows (MEPPOConfig.gap_reduce); the first is
the default, the one that needs no term"""
GAP_DECAY_CHOICES = ("none", "linear")
"""how the predicted-gap term weighs a contact by how far ahead it is (MEPPOConfig.gap_decay);
the first is the default"""


@dataclass
class MEPPOConfig:
    """The MEPPO / PPO2 update (Section IV-D, Eq. 13-19)."""

    algo: str = "meppo"
    """'meppo' (entropy in reward and loss) or 'ppo2' (entropy only as loss regulariser)."""
    learning_rate: float = 1e-3
    """Adam step size for actor and critic (V-A: 0.001)."""
    lr_final: float | None = None
    """Adam step size at the run's `total_steps`, reached linearly from `learning_rate` at
    step 0 (CleanRL's `anneal_lr`); None keeps it constant.  A fine-tune at a constant step
    size wanders between snapshots by about a standard error of the evaluation; decaying it
    lets the last updates settle instead of picking the luckiest snapshot."""
    gamma: float = 0.9
    """discount factor (V-A: 0.9)."""
    gae_lambda: float = 0.95
    """GAE lambda (Eq. 15)."""
    clip: float = 0.2
    """rho, the clipping range of the surrogate (Eq. 19)."""
    epochs: int = 4
    """passes over each rollout per update."""
    minibatches: int = 4
    """minibatches per epoch (split along environment-steps, all robots of a step together)."""
    value_coef: float = 0.5
    """weight of the value loss (Eq. 14)."""
    alpha: float = 0.01
    """temperature: weight of the entropy in the reward (MEPPO only) and in the loss."""
    speed_entropy_weight: float = 1.0
    """weight of the speed component in the entropy MEPPO uses (reward bonus and loss).  The
    executed speed's entropy is largest mid-range and falls steeply towards v_pref, so at
    alpha 0.01 it outweighs the progress a robot makes by driving at full speed (measured:
    `hrmr-navi-v3` holds its speed at about 0.8 v_pref everywhere); below 1 it frees the speed
    while heading and target choice keep their full entropy."""
    center_entropy_bonus: bool = True
    """MEPPO's reward bonus alpha * H centred on the rollout's mean H (`meppo.augment_rewards`:
    the bonus's constant part would be a living cost that collisions escape); False: Eq. 17
    as printed."""
    auto_alpha: bool = False
    """tune alpha towards `target_entropy` (SAC-style log-alpha gradient step)."""
    target_entropy: float = -2.0
    """entropy the auto-tuned alpha aims for (nats, whole action)."""
    alpha_lr: float = 1e-3
    """step size of the log-alpha update when `auto_alpha`."""
    max_grad_norm: float = 0.5
    """gradient-norm clip."""
    normalize_advantages: bool = True
    """standardise advantages per minibatch."""
    near_obstacle_weight: float = 0.0
    """extra loss weight of a robot's step whose nearest observed obstacle is closer than
    `near_obstacle_gap` (surface to surface): such a step counts 1 + this in every mean of
    the update.  At 20 robots the failures are head-on obstacle encounters, about one per 150
    robot-episodes, whose steps are too few to steer an unweighted mean; the weighting
    changes which states the update attends to, not the advantage of any of them (0 = the
    plain mean)."""
    near_obstacle_gap: float = 0.2
    """surface gap [m] below which a step counts as near an obstacle."""
    teacher_weight: float = 0.0
    """weight of the safety teacher's term: at every rollout step whose deterministic command
    (the Gaussian's mean) `policies.safety_filter` finds heading into an obstacle it sees, the
    squared distance of the mean from the filter's safer command (pre-squash) is added to the
    loss, per valid robot-step.  Why: a hand-written filter that knows only the observation
    (obstacles in range, their current velocities) removes nearly every obstacle hit of
    scal-v7 (`tools/reactive_shield.py`), while PPO sees one such hit per ~150 robot-episodes;
    the teacher labels every dangerous state the policy visits, not only those that end in a
    hit (DAgger-style: the policy's own states, the filter's labels).  0 = MEPPO alone."""
    teacher_horizon: int = 8
    """steps the safety teacher looks ahead (`policies.safety_filter`)."""
    teacher_robots: str = "none"
    """which other robots the safety teacher's filter avoids besides the obstacles
    (`policies.safety_filter.ROBOT_CHOICES`: none, parked, all)."""
    teacher_margin: float = 0.0
    """surface gap [m] the safety teacher keeps from what it avoids (0 = touching is the only
    miss).  Why: the network imitates the teacher's command only approximately; a teacher
    that keeps a margin leaves room for that error before it becomes a hit."""
    teacher_prediction: str = "constant"
    """how the safety teacher predicts the obstacles: "constant" (straight on at their current
    velocity, what the robot observes) or "true" (their true future, which the simulator
    knows because obstacles never see the robots).  Why: the network sees the obstacles'
    relations to each other (the inter-agent GCN) and can learn that an obstacle will swerve
    around another one; a constant-velocity teacher labels as if it never did.  The labels
    are the only privileged thing: the network still sees only its observation."""
    teacher_until: str = "horizon"
    """how far the safety teacher holds each command's line: the whole horizon, or until it
    brings the robot onto a free target ("arrival", as `gap_until`), so that it does not
    turn a robot away from its target for what passes beyond it."""
    teacher_grid: str = "5x9"
    """the safety teacher's candidate grid, "SPEEDSxTURNS" (`policies.safety_filter.parse_grid`).
    Why finer: a label is the safe candidate nearest the deterministic command, so on 5x9 it
    overshoots the change that would do by up to half a grid step (7.5 degrees, an eighth of
    v_pref); on 9x25 the labels of scal-v9 at 20 robots lie half as far from its mean, and a fit
    to them carries over to held-out encounters somewhat better (`tools/teacher_error.py
    --grid`).  Trained with it (run G72) scal-v9's recipe reached the same success as with 5x9
    (0.948 against 0.946 on seed 777), so the default stays."""
    teacher_side: str = "nearest"
    """which of the candidates that stay clear the longest the safety teacher labels with:
    "nearest" the robot's own command, or "behind" the first obstacle it would touch (the
    nearest of those turning towards where it comes from; `policies.safety_filter.SIDES`).
    Why: the nearest safe command takes the side the policy's command leans to, so similar
    encounters get labels on either side, and fitted offline the held-out heading error
    rises; with "behind" it falls (`tools/teacher_error.py --side`).  Trained with it (run
    G75) the policy broke: 0.826 / 0.752 at 12 / 15 robots on seed 777, three times scal-v9's
    obstacle hits, as a label on the other side from the policy's command pulls its mean to
    the middle.  So the default stays "nearest"."""
    teacher_mirror: bool = False
    """the safety teacher's term also takes each labelled env-step in the mirrored world (y ->
    -y in every robot's frame, the label's heading change negated; `policies.symmetry`), the
    two terms averaged.  Why: fitted to the labels, the network learns the encounters it is
    shown rather than the rule (`tools/teacher_error.py --fit-steps`); the mirror is an exact
    second set of encounters, tied to the first, at the cost of a second forward pass over the
    labelled env-steps.  Measured, it does not help: the labels carry the policy's side of
    passing, so a label and its mirror pull nearly the same input two ways, and the offline
    fit's held-out heading error rises further with it (`tools/teacher_error.py --mirror`;
    policies/training/README.md, "Runs L1-L4, G72-G73")."""
    teacher_space: str = "raw"
    """where the teacher's squared distance is taken: "raw" (the Gaussian's pre-squash u) or
    "command" (tanh u, the command's share of its range).  Why "command": the filter's grid
    rounds a mean at 0.9-0.97 of v_pref up to full speed, whose pre-squash label sits at the
    squash's edge (u = 2.65, `policies.model.RAW_LIMIT`), so in raw space about 80% of the
    term pulls speeds the robot already nearly has further into saturation instead of the
    heading change that avoids the obstacle (scal-v9 at 20 robots, `tools/teacher_error.py`)."""
    teacher_components: str = "both"
    """which of the command's two parts the teacher's term pulls towards the label: "both",
    "speed" or "heading" (the heading change).  Why: fitted offline to scal-v9's labels, the
    network takes in the teacher's speeds (the held-out speed error falls) but not its heading
    changes (the held-out heading error rises, with 8 times the labels too:
    `tools/teacher_error.py --fit-steps`), so the heading part may pull the policy towards
    what it cannot generalise.  Measured, it does not: on the speed only (run G74) scal-v9's
    recipe fell to 0.933 on seed 777 (scal-v9 0.946), so the default stays "both"."""
    teacher_envs: int = 0
    """this many of each rollout's envs run the deterministic policy (the Gaussian's mean,
    the most likely target) and give the safety teacher's labels only, not PPO's samples.
    Why: the network is executed deterministically, so the states whose labels matter are
    the deterministic policy's; the sampled envs visit states its noise leads to (DAgger
    labels the learner's own state distribution). 0 = every env is sampled."""

    gap_weight: float = 0.0
    """weight of the predicted-gap term (`policies.gap_loss`): per valid robot-step, how far
    the deterministic command's predicted surface gap to each obstacle it sees (and to the
    `gap_robots`) falls below `gap_margin` within `gap_horizon` steps, both held straight on.
    Why: behind the safety filter scal-v9 loses no encounter with an obstacle that kept its
    course (12 of its 25 hits alone at 20 robots); this is the gradient of that check's gap,
    not a label from its grid.  0 = off (the paper has no such term)."""
    gap_horizon: int = 12
    """steps ahead the predicted-gap term looks (the teacher's 12 in scal-v9's recipe)"""
    gap_margin: float = 0.05
    """surface gap [m] below which the predicted-gap term charges a command.  Measured at
    weight 20 (runs G76, G77, G55): 0 / 0.025 / 0.05 m reach 0.958 / 0.966 / 0.972 at 12 robots
    with 2.3 / 2.7 / 3.0-3.2 s of extra time, and time out at 18-20 robots whatever the
    margin (0.018-0.042)."""
    gap_robots: str = "parked"
    """which other robots the predicted-gap term avoids besides the obstacles: none, parked
    (standing still), or all (each straight on at its observed velocity)"""
    gap_until: str = "horizon"
    """how far the predicted-gap term holds the command's line: the whole horizon, or until
    the line first brings the robot onto a free target ("arrival"), where it claims it and
    stands.  Why: G55 and G58 (`horizon`) timed out at 18-20 robots; a robot heading for a
    target with an obstacle's path beyond it was charged for a stretch it never drives."""
    gap_reduce: str = "sum"
    """how a command's shortfalls below the margin make its charge: `sum` over every row it
    comes too near, or `max`, only the largest.  Why: G77's last robots that time out at 20
    robots hardly head for their targets (`tools/timeouts.py`); a sum grows with every row in
    view, so in a crowd it could outweigh the pull to the target however
    little each contact is.  `max` charges a crowded command as much as its worst contact
    alone, which is what the safety filter tests.  Measured, it is not the cause: with `max`
    the timeouts at 20 robots stay (runs G84, G85: 0.048 and 0.038), and a charged command
    has 1.07-1.12 rows charged (`tools/gap_charges.py`), so the default stays `sum`."""
    gap_decay: str = "none"
    """how the predicted-gap term weighs a predicted contact by when it comes: `none`, alike
    over the whole horizon, or `linear`, from 1 one step ahead down to 1/horizon at its end.
    Why: the last robot of an episode, its target far off, finds the command straight at it
    charged in 0.34-0.39 of its steps (twice as often as in the crowd; `tools/gap_charges.py`),
    and the term's policies go round every such crossing, however far ahead, where a robot
    that re-decides every step could still avoid a distant one later; the 8-step look-ahead
    that did not time out (G64) also lost the term's gain at 12 robots.  Measured at weight
    20: run G86 kept the gain with no timeouts (0.970 / 0.958 / 0.952 / 0.954 on seed 777,
    shipped as hrmr-navi-scal-v10), its repeat G87 timed out at 15-20 robots (0.918): one
    good draw, not yet a reliable recipe."""
    gap_max_robots: int = 0
    """the predicted-gap term only in the updates whose rollout has at most this many robots
    (a curriculum's smaller stages); 0 = in every update.  Why: with a 12-step look-ahead the
    term wins encounters at 12-15 robots, but at 18-20 the last robots shy away from their
    targets and time out (0.022-0.042 of the episodes at 20 robots at margins 0-0.05 m: runs
    G76, G77, G55), where scal-v9 without it already reaches the paper.  The model can tell
    the crowd: every robot observes every target.  Measured, it does not keep them out (run
    G78, up to 16 robots: timeouts 0.020 at 20 robots and more obstacle hits there), so the
    default stays 0."""

    def __post_init__(self) -> None:
        if self.algo not in ("meppo", "ppo2"):
            raise ValueError(f"algo must be 'meppo' or 'ppo2', not {self.algo!r}")
        if self.lr_final is not None and not 0.0 <= self.lr_final <= self.learning_rate:
            raise ValueError(f"lr_final must be in [0, learning_rate {self.learning_rate}], "
                             f"got {self.lr_final}")
        if not 0.0 <= self.speed_entropy_weight <= 1.0:
            raise ValueError(
                f"speed_entropy_weight must be in [0, 1], got {self.speed_entropy_weight}")
        if not 0.0 < self.alpha < math.inf:  # the trainer keeps (and auto_alpha tunes) its log
            raise ValueError(f"alpha must be > 0 and finite, got {self.alpha} (for a near "
                             "absence of the entropy terms take a small one, e.g. 1e-4)")
        if not self.near_obstacle_weight >= 0.0:
            raise ValueError(
                f"near_obstacle_weight must be >= 0, got {self.near_obstacle_weight}")
        if not self.near_obstacle_gap > 0.0:
            raise ValueError(f"near_obstacle_gap must be > 0, got {self.near_obstacle_gap}")
        if not (self.teacher_weight >= 0.0 and math.isfinite(self.teacher_weight)):
            raise ValueError(f"teacher_weight must be a number >= 0, got {self.teacher_weight}")
        from policies.safety_filter import (
            MAX_HORIZON,
            PREDICTIONS,
            ROBOT_CHOICES,
            SIDES,
            parse_grid,
        )

        if self.teacher_robots not in ROBOT_CHOICES:
            raise ValueError(f"teacher_robots must be one of {ROBOT_CHOICES}, got "
                             f"{self.teacher_robots!r}")

        if not 1 <= self.teacher_horizon <= MAX_HORIZON:
            raise ValueError(f"teacher_horizon must be 1 to {MAX_HORIZON} steps, got "
                             f"{self.teacher_horizon}")
        if not (self.teacher_margin >= 0.0 and math.isfinite(self.teacher_margin)):
            raise ValueError(f"teacher_margin must be a number >= 0 [m], got {self.teacher_margin}")
        if self.teacher_prediction not in PREDICTIONS:
            raise ValueError(f"teacher_prediction must be one of {PREDICTIONS}, got "
                             f"{self.teacher_prediction!r}")
        if self.teacher_space not in TEACHER_SPACES:
            raise ValueError(f"teacher_space must be one of {TEACHER_SPACES}, got "
                             f"{self.teacher_space!r}")
        if self.teacher_side not in SIDES:
            raise ValueError(f"teacher_side must be one of {SIDES}, got {self.teacher_side!r}")
        if self.teacher_components not in TEACHER_COMPONENTS:
            raise ValueError(f"teacher_components must be one of {TEACHER_COMPONENTS}, got "
                             f"{self.teacher_components!r}")
        if not self.teacher_envs >= 0:
            raise ValueError(f"teacher_envs must be >= 0, got {self.teacher_envs}")
        if self.teacher_components != "both" and self.teacher_weight == 0.0:
            raise ValueError("teacher_components needs teacher_weight > 0 (it chooses what the "
                             "teacher's term pulls)")
        if self.teacher_mirror and self.teacher_weight == 0.0:
            raise ValueError("teacher_mirror needs teacher_weight > 0 (it mirrors the "
                             "teacher's term)")
        if self.teacher_envs and self.teacher_weight == 0.0:
            raise ValueError("teacher_envs needs teacher_weight > 0 (their only use is the "
                             "teacher's labels)")
        if not (self.gap_weight >= 0.0 and math.isfinite(self.gap_weight)):
            raise ValueError(f"gap_weight must be a number >= 0, got {self.gap_weight}")
        if not 1 <= self.gap_horizon <= MAX_HORIZON:
            raise ValueError(f"gap_horizon must be 1 to {MAX_HORIZON} steps, got "
                             f"{self.gap_horizon}")
        if not (self.gap_margin >= 0.0 and math.isfinite(self.gap_margin)):
            raise ValueError(f"gap_margin must be a number >= 0 [m], got {self.gap_margin}")
        try:
            parse_grid(self.teacher_grid)
        except ValueError as error:
            raise ValueError(f"teacher_grid: {error}") from None
        if self.teacher_until not in UNTIL_CHOICES:
            raise ValueError(f"teacher_until must be one of {UNTIL_CHOICES}, got "
                             f"{self.teacher_until!r}")
        if self.gap_until not in UNTIL_CHOICES:
            raise ValueError(f"gap_until must be one of {UNTIL_CHOICES}, got {self.gap_until!r}")
        if self.gap_robots not in ROBOT_CHOICES:
            raise ValueError(f"gap_robots must be one of {ROBOT_CHOICES}, got "
                             f"{self.gap_robots!r}")
        for name, choices in (("gap_reduce", GAP_REDUCE_CHOICES),
                              ("gap_decay", GAP_DECAY_CHOICES)):
            value = getattr(self, name)
            if value not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {value!r}")
            if value != choices[0] and self.gap_weight == 0.0:
                raise ValueError(f"{name} needs gap_weight > 0 (it shapes the predicted-gap "
                                 "term)")
        if not self.gap_max_robots >= 0:
            raise ValueError(f"gap_max_robots must be >= 0, got {self.gap_max_robots}")
        if self.gap_max_robots and self.gap_weight == 0.0:
            raise ValueError("gap_max_robots needs gap_weight > 0 (it limits the predicted-gap "
                             "term)")


@dataclass
class RunConfig:
    """One training run: sizes of a rollout, budget, seeding, threads, logging."""

    num_envs: int = 24
    """parallel environments (V-A: 24)."""
    steps_per_update: int = 640
    """environment steps per env between updates (V-A: 640)."""
    total_steps: int = 2_000_000
    """budget in environment steps (num_envs x steps, all robots of an env count as one)."""
    seed: int = 0
    """seed of torch, numpy and the environments."""
    threads: int = 0
    """torch intra-op threads; 0 = the machine's cores."""
    checkpoint_every_s: float = 180.0
    """wall seconds between checkpoints (one is always written at the end)."""
    curriculum: list = field(default_factory=list)
    """optional [[from_step, robots, obstacles], ...]: counts switch at those steps."""
    update_chunk: int = 480
    """env-steps per forward/backward pass inside a minibatch, the gradient accumulated over
    the passes: the same update, faster (activations the allocator can reuse, see
    `meppo.update`); 0 = the whole minibatch in one pass."""
    snapshot_every: int = 0
    """every this many updates also keep OUT_u<update>.pt, so that a checkpoint can be picked
    afterwards on a validation seed (a run's last one is not always its best); 0 = none."""
    init_from_sha256: str = ""
    """sha256 of the checkpoint file whose weights the run started from (`--init-from`); ""
    for a run from scratch or one saved before the field existed. `hrmr average` reads it:
    only fine-tunes of one policy can be averaged."""

    @property
    def batch_steps(self) -> int:
        """environment steps per update."""
        return self.num_envs * self.steps_per_update


LEGACY_MODEL_FIELDS = {"max_observed": 0, "max_targets": 0, "obstacle_closing": False,
                       "intents": False, "own_intent": False, "speed_headroom": 1.0,
                       "clearance": False, "clearance_gain": 1.0, "last_turn": False}
"""what a checkpoint saved before a ModelConfig field existed was trained with (so a new
default never changes an old policy)"""


def model_config_of(data: dict) -> ModelConfig:
    """A checkpoint's ModelConfig, strictly; fields it predates take their legacy values."""
    return from_dict(ModelConfig, {**LEGACY_MODEL_FIELDS, **data})


def recipe_speed_entropy_weight(checkpoint: dict | None) -> float:
    """The `speed_entropy_weight` a checkpoint was trained with (MEPPOConfig's default for
    checkpoints that predate it or carry no recipe): the trainer node trains on with it, and
    the robots of a ROS training run must weight the entropy they report alike."""
    recipe = (checkpoint or {}).get("meppo_config") or {}
    return float(recipe.get("speed_entropy_weight", MEPPOConfig.speed_entropy_weight))


def to_dict(config) -> dict:
    """A dataclass as a plain dict (str/int/float/bool/list/dict only)."""
    return dataclasses.asdict(config)


def from_dict(cls, data: dict):
    """Build `cls` from a plain dict, strictly: an unknown key is an error."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    return cls(**data)
