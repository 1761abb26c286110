"""LOOP and Safe LOOP (Sikchi, Zhou, Held, CoRL 2021): OmniSafe 0.5 SafeLOOP's planner
budget and model; SAC for the terminal value and the actor-guided candidates."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from case_rl.agents.offpolicy_config import OffPolicyTrainConfig, QCriticConfig, SACActorConfig
from case_rl.config import Config, ConfigError, ModelConfig, _positive


@dataclass(frozen=True)
class PlannerConfig:
    """ARC (core/planners.py), OmniSafe SafeLOOP's values."""

    _SECTION: ClassVar[str] = "planner"
    horizon: int = 3
    iterations: int = 5
    samples: int = 100  # Gaussian candidates per iteration
    actor_candidates: int = 5  # sequences the SAC actor proposes through the model
    elites: int = 0  # 0: weight all candidates (OmniSafe / LOOP)
    temperature: float = 1.0
    cost_temperature: float = 100.0
    momentum: float = 0.1
    init_var: float = 0.1
    var_max: float = 2.0
    min_feasible: int = 20  # Safe LOOP: fewer feasible candidates -> minimise cost
    # not OmniSafe's (its x1000/H scaling made nothing feasible at limit 1): a candidate is
    # feasible when its per-step worst-member costs, summed over the horizon, stay <= this;
    # with the task's 0/1 cost, 0.5 means "no member predicts a violation"
    cost_limit: float = 0.5
    # where Safe LOOP's cost comes from: the task's I(s) when it has one ("auto" / "known",
    # the paper's LOOP is told the constraint), else the model's cost head ("learned")
    cost_source: Literal["auto", "known", "learned"] = "auto"
    # not in LOOP: episodes of SAC-actor exploration before the planner takes over (its
    # model is untrained before that)
    warmup_episodes: int = 1

    def validate(self) -> None:
        _positive(self, "horizon", "iterations", "samples", "temperature",
                  "cost_temperature", "var_max", "init_var")
        if self.actor_candidates < 0 or self.elites < 0 or self.min_feasible < 0:
            raise ConfigError("planner.actor_candidates, elites and min_feasible must be >= 0")
        if self.elites > self.samples + self.actor_candidates:
            raise ConfigError("planner.elites must be <= samples + actor_candidates")
        if not 0.0 <= self.momentum < 1.0:
            raise ConfigError("planner.momentum must lie in [0, 1)")
        if self.warmup_episodes < 1:
            raise ConfigError("planner.warmup_episodes must be >= 1 (the model trains "
                              "after the first episode)")


def _loop_model() -> ModelConfig:
    # OmniSafe SafeLOOP: 5 members of 4 x 200 swish
    return ModelConfig(ensemble_size=5, activation="silu")


@dataclass(frozen=True)
class LOOPConfig(Config):
    ALGO: ClassVar[str] = "loop"
    SAFE: ClassVar[bool] = False
    model: ModelConfig = field(default_factory=_loop_model)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    actor: SACActorConfig = field(default_factory=SACActorConfig)
    critic: QCriticConfig = field(default_factory=QCriticConfig)
    train: OffPolicyTrainConfig = field(default_factory=OffPolicyTrainConfig)


@dataclass(frozen=True)
class SafeLOOPConfig(LOOPConfig):
    ALGO: ClassVar[str] = "safe-loop"
    SAFE: ClassVar[bool] = True
