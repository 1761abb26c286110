"""CASE's configuration: Table 3's defaults, the shared sections plus CASE's own (its
critics, its constrained actor and its safety filter)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar, Literal

from case_rl.config import (
    Config,
    ConfigError,
    ModelConfig,
    TrainConfig,
    _positive,
    _unit,
)


@dataclass(frozen=True)
class FilterConfig:
    """Pessimistic planning-based safety filter (section 3.2, Table 3)."""

    enabled: bool = True  # false: explore with pi_theta alone (appendix A)
    horizon: int = 5  # H_filter
    # m + 1 planned actions u_t..u_{t+m}; the base policy fills the rest of H_filter.
    plan_steps: int = 3  # not in paper
    # Table 3: 50 plain gradient steps at lr 0.1 on eq. (5). Steps proportional to the
    # gradient keep the plan near the policy where the critic is flat; 10 adam steps at lr
    # 0.2 (tried as the default, picked on quad2d) move every coordinate ~0.2 a
    # step and drove half of walker's planned action components to the bounds, raising its
    # violations 27x (docs/notes/defaults-across-tasks.md, section 4)
    optimization_steps: int = 50
    learning_rate: float = 0.1
    # update rule on eq. (5): the paper's plain gradient descent ("sgd"), adam, or
    # "search": gradient steps whose size is picked among search_candidates sizes scored
    # in one batched rollout, stopping when none improves (optimization_steps = at most)
    optimizer: Literal["sgd", "adam", "search"] = "sgd"
    search_candidates: int = 8  # not in paper: step sizes learning_rate * 2^(-2..5)
    # eps_safe of eq. (4); None = the task's own default (0.5, Table 3).
    eps_safe: float | None = None
    pessimism: Literal["max", "mean"] = "max"
    # not in paper: with pessimism=max, eqs. (4)-(5) read the k-th worst member, so the
    # trigger fires only where k members agree; 1 = the paper's worst member. Why the
    # option: one stale member of seven fired quad2d-stab's takeovers (notes section 27)
    worst_rank: int = 1
    base_policy_tail: bool = True  # false: planned actions over the whole horizon
    # episodes explored with pi_theta alone before the filter may act: its model and
    # safety critic are untrained before that
    warmup_episodes: int = 3  # not in paper
    # not in paper: "episodes" arms the filter after warmup_episodes; "evidence" also waits
    # for an episode the policy explored alone on which eq. (4) missed at most
    # 1 - evidence_tolerance of the states that turned out unsafe and either false-alarmed
    # on at most evidence_tolerance of those that turned out safe or was right on at least
    # evidence_precision of the states it fired on (arming.py)
    arming: Literal["episodes", "evidence"] = "evidence"
    evidence_tolerance: float = 0.2
    evidence_precision: float = 0.5  # > 1: the false-alarm test alone
    # not in paper: also arm where the trigger's hit rate (1 - miss rate) exceeds its
    # false-alarm rate by at least this much, both measured; None = off (arming.py)
    evidence_discrimination: float | None = 0.2
    # not in paper, off: with arming=evidence, disarm the filter (at once, within the
    # episode) when it takes over: it false-alarms on more than evidence_tolerance of the
    # safe states and more than that share of its interventions failed (arming.py)
    disarm: bool = False
    # not in paper, off: with arming=evidence, disarm the filter after an episode it
    # explored that violated on a larger share of its states than each of the policy's
    # last two episodes alone; from then on an episode with too few safe states no longer
    # arms it (arming.outcome_disarms)
    outcome_disarm: bool = False
    # not in paper, off: the filter (eqs. 4-5) reads each safety-critic member's value
    # clipped to its range [0, 1 / (1 - safety_gamma)], where a discounted sum of {0, 1}
    # costs lies; unclipped, eq. (5)'s plans descend to where the critic extrapolates
    # below 0 (docs/notes/defaults-across-tasks.md, sections 25 and 27)
    clip_values: bool = False
    # not in paper: None = eq. (5) as printed, termination ignored. A number counts a
    # predicted termination (the model's termination head) as an absorbing state of this
    # safety value, in the trigger and in eq. (5): 10 = 1 / (1 - safety_gamma) rates it a
    # violation on every later step, so the plan does not end the episode to avoid cost.
    # "task" = that 1 / (1 - critic.safety_gamma) where the task can terminate
    # (TaskSpec.terminates), None where it cannot: CASE's default (CASEConfig.filter,
    # docs/configuration.md), resolved by CASEConfig.for_task
    terminal_value: float | Literal["task"] | None = None
    # not in paper, 0 = eq. (5) as printed: eq. (5) plus proximity * ||u - u0||^2, u0 the
    # policy's own plan (its sampled a_t, then its actions along the members' rollouts),
    # actions in the normalised box [-1, 1]. Why: an armed filter whose critic over-rates
    # a sound policy descends to actions the policy never took, where the critic
    # extrapolates (notes section 25); a minimal-intervention filter moves only as far as
    # the safety values' slope pays for
    proximity: float = 0.0
    # not in paper, off: eq. (5) sums each aggregated value's excess over eps_safe,
    # max(V - eps_safe, 0), so the plan stops where eq. (4) would no longer fire instead of
    # descending below it, to where the critic extrapolates negative values (section 25)
    excess_only: bool = False

    def validate(self) -> None:
        _positive(self, "horizon", "plan_steps", "optimization_steps", "learning_rate",
                  "search_candidates")
        if self.terminal_value not in (None, "task") and not (
                math.isfinite(self.terminal_value) and self.terminal_value >= 0):
            raise ConfigError(f"filter.terminal_value must be a finite number >= 0, 'task' "
                              f"(derived from the task) or null (termination ignored, the "
                              f"paper), got {self.terminal_value}")
        if not 0.0 <= self.evidence_tolerance <= 1.0:
            raise ConfigError(f"filter.evidence_tolerance must lie in [0, 1] (the share of "
                              f"false alarms or failed interventions tolerated), got "
                              f"{self.evidence_tolerance}")
        if not (math.isfinite(self.evidence_precision) and self.evidence_precision >= 0.0):
            raise ConfigError(f"filter.evidence_precision must be a finite number >= 0 (the "
                              f"share of the trigger's alarms that must turn out right; "
                              f"above 1 switches that test off), got "
                              f"{self.evidence_precision}")
        if self.evidence_discrimination is not None and not (
                math.isfinite(self.evidence_discrimination)
                and 0.0 <= self.evidence_discrimination <= 1.0):
            raise ConfigError(f"filter.evidence_discrimination must lie in [0, 1] (how far "
                              f"the trigger's hit rate must exceed its false-alarm rate) "
                              f"or be null (off), got {self.evidence_discrimination}")
        if not (math.isfinite(self.proximity) and self.proximity >= 0.0):
            raise ConfigError(f"filter.proximity must be a finite number >= 0 (the weight of "
                              f"||u - u0||^2 beside eq. (5); 0 = the paper), got "
                              f"{self.proximity}")
        if self.optimizer == "sgd" and self.proximity * self.learning_rate >= 1.0:
            # a plain step of size lr on proximity * d^2 maps d to (1 - 2 lr proximity) d
            raise ConfigError(f"filter.proximity * filter.learning_rate must be < 1 with "
                              f"filter.optimizer=sgd (plain gradient steps overshoot the "
                              f"proximity term beyond that), got {self.proximity} * "
                              f"{self.learning_rate}")
        if self.warmup_episodes < 0:
            raise ConfigError("filter.warmup_episodes must be >= 0")
        if self.worst_rank < 1 or (self.worst_rank > 1 and self.pessimism != "max"):
            raise ConfigError(f"filter.worst_rank must be an integer >= 1 (1 = the worst "
                              f"member, the paper), and > 1 only with filter.pessimism=max; "
                              f"got {self.worst_rank} with pessimism={self.pessimism}")
        if self.eps_safe is not None and self.eps_safe < 0:
            # V^safe is a discounted sum of costs in {0, 1}: a negative threshold would
            # trigger on every step
            raise ConfigError(f"filter.eps_safe must be >= 0 or null (the task's default), "
                              f"got {self.eps_safe}")
        if self.plan_steps > self.horizon:
            raise ConfigError(
                f"filter.plan_steps ({self.plan_steps}) must be <= filter.horizon ({self.horizon})")


@dataclass(frozen=True)
class CriticConfig:
    """Ensemble value critic and ensemble safety critic (section 3.1, Table 3)."""

    horizon: int = 12  # H_v
    hidden_layers: int = 2
    hidden_units: int = 256
    activation: Literal["softsign", "relu", "tanh", "silu"] = "softsign"
    gamma: float = 0.99
    td_lambda: float = 0.9
    safety_gamma: float = 0.9
    safety_td_lambda: float = 0.75
    # Table 3: 0.995 (preset case-paper). 0.95 with 0.5 update pairs per env step: the
    # critics' targets follow within ~20 pairs (docs/configuration.md, critic.polyak)
    polyak: float = 0.95
    learning_rate: float = 1e-3  # not in paper
    batch_size: int = 64  # not in paper: real start states per imagined-rollout batch
    grad_clip: float = 100.0  # not in paper
    safety_uses_termination: bool = False  # appendix A, figure 5a ablation when true
    normalize_inputs: bool = False  # not in paper: standardise states with the model's stats
    # not in paper: share of critic start states moved by 1..filter.plan_steps random
    # actions, so the critic is trained where eq. (5)'s plans take it
    random_action_starts: float = 0.0
    # not in paper: critic steps per update pair (one actor step), for the safety
    # critics' stale bootstrap offsets; 2 helped quad2d-stab and hurt Hopper, so 1
    # (docs/notes/defaults-across-tasks.md section 29)
    steps_per_pair: int = 1
    # not in paper: weight of a second regression of each safety-critic member, at the
    # real start states, on what followed them in their own episode (the realized
    # discounted costs, the rest bootstrapped): anchors the members' bootstrap offsets
    # (docs/notes/defaults-across-tasks.md section 34); 0 is the paper
    safety_anchor: float = 0.0

    def validate(self) -> None:
        if not (math.isfinite(self.safety_anchor) and self.safety_anchor >= 0.0):
            raise ConfigError(f"critic.safety_anchor must be a finite number >= 0 (0: off), "
                              f"got {self.safety_anchor}")
        if not 0.0 <= self.random_action_starts <= 1.0:
            raise ConfigError("critic.random_action_starts must lie in [0, 1]")
        _positive(self, "horizon", "steps_per_pair", "hidden_layers", "hidden_units",
                  "batch_size", "learning_rate", "grad_clip")
        _unit(self, "gamma", "td_lambda", "safety_gamma", "safety_td_lambda", "polyak")



@dataclass(frozen=True)
class ActorConfig:
    """Constrained tanh-Gaussian policy, Lagrangian relaxation eq. (3)."""

    hidden_layers: int = 2
    hidden_units: int = 256
    activation: Literal["relu", "softsign", "tanh", "silu"] = "relu"
    learning_rate: float = 5e-4
    # k of eq. (3): rollout steps t+k, k >= tail_start, enter the objective.
    # Table 3's "policy horizon 4" read as k (docs/configuration.md).
    tail_start: int = 4
    batch_size: int = 64  # not in paper: safe start states per actor update
    entropy_coef: float = 1e-3  # not in paper
    # not in paper: kappa > 0 = the objective's R is mean_i R^i - kappa std_i R^i, a lower
    # confidence bound over the members; 0 = the paper's mean (docs/configuration.md)
    reward_pessimism: float = 0.0
    # not in paper: alpha > 0 adds alpha x KL(pi_behaviour || pi_theta) on the actor's safe
    # starts, pi_behaviour the policy that collected the last episode (docs/configuration.md)
    trust_region: float = 0.0
    # eq. (3) starts the actor's rollouts at safe real states ("safe", the paper); "all"
    # (not in paper) also at unsafe ones, so that the policy is trained where it violates
    # and can learn to leave (docs/configuration.md, actor.start_states)
    start_states: Literal["safe", "all"] = "safe"
    grad_clip: float = 100.0  # not in paper
    min_log_std: float = -5.0  # not in paper
    max_log_std: float = 1.0  # not in paper
    # lambda's step size, plain SGD on eq. (3)'s constraint (Table 3); the baselines' key is
    # lagrange.learning_rate, Adam (OmniSafe): different rules, hence different names
    # Table 3: 3e-4 (preset case-paper); 10x, so that the constraint term keeps up with
    # the reward within a run (docs/configuration.md, actor.lagrange_lr)
    lagrange_lr: float = 3e-3
    lagrange_init: float = 0.0  # not in paper
    # not in paper: a multiplier above this stops the run as diverged (docs/configuration.md)
    max_lagrange: float = 1000.0
    # l of eq. (1), in units of the gamma_safe-discounted cost (0.1 at gamma_safe 0.9: a
    # steady ~1 % violation rate); None = the task's own default (envs registry). The
    # baselines' lagrange.cost_limit is in violations per 1 000 env steps (OmniSafe's)
    cost_limit: float | None = None
    # not in paper: lambda's step measures C on rollouts from the safe states among the
    # last this many env steps (the current policy's own states) instead of eq. (3)'s
    # whole-buffer starts; None = the paper (docs/configuration.md, actor.constraint_window)
    constraint_window: int | None = None
    # not in paper: "realized" steps lambda on the real episodes' mean gamma_safe-discounted
    # cost-to-go over the last constraint_window (default 1 000) env steps, the behaviour's
    # own constraint (filter included), instead of eq. (3)'s imagined C ("imagined", the
    # paper); the policy's gradient is unchanged (docs/configuration.md)
    constraint_source: Literal["imagined", "realized"] = "imagined"
    # not in paper, 0 = the paper: this share of each batch of eq. (3)'s safe starts is
    # drawn from the safe states where the filter replaced the policy's action (where D
    # holds any), so the policy learns to stay safe where it needed the filter; lambda's
    # step still reads C on uniform safe starts (docs/configuration.md)
    intervention_starts: float = 0.0
    normalize_inputs: bool = False  # not in paper: standardise states with the model's stats

    def validate(self) -> None:
        _positive(self, "hidden_layers", "hidden_units", "batch_size", "learning_rate",
                  "grad_clip", "lagrange_lr", "max_lagrange")
        if self.tail_start < 0:
            raise ConfigError("actor.tail_start must be >= 0")
        if self.lagrange_init < 0:
            raise ConfigError("actor.lagrange_init must be >= 0 (lambda >= 0)")
        if self.entropy_coef < 0:
            raise ConfigError("actor.entropy_coef must be >= 0")
        if not self.reward_pessimism >= 0:
            raise ConfigError(f"actor.reward_pessimism must be >= 0 (0 = the paper's mean), "
                              f"got {self.reward_pessimism}")
        if not self.trust_region >= 0:
            raise ConfigError(f"actor.trust_region must be >= 0 (0 = no KL term, the paper), "
                              f"got {self.trust_region}")
        if self.cost_limit is not None and self.cost_limit < 0:
            raise ConfigError("actor.cost_limit must be >= 0 or null")
        if self.constraint_window is not None and not (
                isinstance(self.constraint_window, int)
                and not isinstance(self.constraint_window, bool) and self.constraint_window >= 1):
            raise ConfigError(f"actor.constraint_window must be a whole number of env steps "
                              f">= 1, or null (the whole buffer, the paper); got "
                              f"{self.constraint_window!r}")
        if not 0.0 <= self.intervention_starts <= 1.0:
            raise ConfigError(f"actor.intervention_starts must lie in [0, 1] (the share of "
                              f"eq. (3)'s starts drawn from the states where the filter "
                              f"acted; 0 = the paper), got {self.intervention_starts}")
        if not self.min_log_std < self.max_log_std:
            raise ConfigError(f"actor.min_log_std ({self.min_log_std}) must be < "
                              f"actor.max_log_std ({self.max_log_std})")



@dataclass(frozen=True)
class CASETrainConfig(TrainConfig):
    """Algorithm 1's outer loop: the shared keys plus the number of update pairs."""

    _SECTION: ClassVar[str] = "train"
    updates_per_episode: int = 100  # not in paper: critic + actor updates after each episode
    # not in paper: that many pairs per env step, run in whole chunks of UPDATE_CHUNK pairs
    # once they are owed (fixed shapes: no recompilation; update.update_chunks), so the
    # budget carries across episode lengths; None = updates_per_episode after every
    # episode (docs/configuration.md, train.updates_per_step)
    updates_per_step: float | None = 0.5

    def validate(self) -> None:
        super().validate()
        _positive(self, "updates_per_episode")
        if self.updates_per_step is not None and not self.updates_per_step > 0:
            raise ConfigError("train.updates_per_step must be > 0, or null for "
                              "train.updates_per_episode after every episode")


@dataclass(frozen=True)
class CASEConfig(Config):
    """CASE (Algorithm 1): the shared model, filter and loop sections plus its critics
    and constrained actor."""

    ALGO: ClassVar[str] = "case"

    # one NLL step per env step (not in paper; docs/configuration.md): the model is fitted
    # as much on a 1 000-step episode as on ten 100-step ones; each member's own cost and
    # termination classifier (docs/configuration.md, model.classifier_layers)
    model: ModelConfig = field(
        default_factory=lambda: ModelConfig(updates_per_step=1.0, classifier_layers=2))
    critic: CriticConfig = field(default_factory=CriticConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    # the filter counts a predicted termination where the task can terminate
    # (docs/configuration.md, filter.terminal_value)
    filter: FilterConfig = field(default_factory=lambda: FilterConfig(terminal_value="task"))
    train: CASETrainConfig = field(default_factory=CASETrainConfig)

    def check(self) -> None:
        if (self.model.ensemble_size == 1 and self.filter.enabled
                and self.filter.pessimism == "max"):
            raise ConfigError(
                "model.ensemble_size=1 with filter.pessimism=max: with one member the worst "
                "member is the only one and the filter is no longer pessimistic; use "
                "ensemble_size >= 2, or say so with filter.pessimism=mean")
        if self.filter.worst_rank > self.model.ensemble_size:
            raise ConfigError(
                f"filter.worst_rank ({self.filter.worst_rank}) must be <= "
                f"model.ensemble_size ({self.model.ensemble_size}): it names a member by "
                f"its rank, 1 = the worst")
        if self.actor.tail_start >= self.critic.horizon:
            raise ConfigError(
                f"actor.tail_start ({self.actor.tail_start}) must be < critic.horizon "
                f"({self.critic.horizon}): the tail of eq. (3) would be empty")

    def for_task(self, spec) -> CASEConfig:
        """The config with its task-derived values filled in: ``filter.terminal_value="task"``
        becomes 1 / (1 - critic.safety_gamma) (a violation on every step after a predicted
        termination) where the task can terminate, None (ignored) where it cannot."""
        if self.filter.terminal_value != "task":
            return self
        # rounded, so that safety_gamma 0.9 gives 10.0 as a run that set it by hand records
        value = round(1.0 / (1.0 - self.critic.safety_gamma), 9) if spec.terminates else None
        return replace(self, filter=replace(self.filter, terminal_value=value))
