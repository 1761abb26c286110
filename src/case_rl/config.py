"""Configuration: one frozen dataclass of defaults per component.

Defaults are the paper's Table 3. Values the paper does not give are marked
``# not in paper`` and their reasons are in ``docs/configuration.md``.
Any value can be overridden with a dotted key (``filter.enabled=false``); unknown
keys and badly typed values raise :class:`ConfigError` naming the key and what is
accepted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from case_rl.errors import CaseRLError


class ConfigError(CaseRLError, ValueError):
    """A configuration key or value is not accepted."""


@dataclass(frozen=True)
class ModelConfig:
    """Probabilistic ensemble transition model (appendix B, Table 3)."""

    ensemble_size: int = 7  # B
    hidden_layers: int = 4
    hidden_units: int = 200
    activation: Literal["softsign", "relu", "tanh", "silu"] = "softsign"
    learning_rate: float = 1e-3
    batch_size: int = 256  # not in paper
    updates_per_episode: int = 100  # not in paper
    min_logvar: float = -10.0  # not in paper: soft lower bound of the learned log-variance
    max_logvar: float = 0.5  # not in paper: soft upper bound of the learned log-variance
    weight_decay: float = 1e-5  # not in paper
    # not in paper: "learned" = the cost head's P(I(s') = 1) in imagination (the paper);
    # "known" = the task's own cost function of the state (TaskSpec.state_cost)
    cost_source: Literal["learned", "known"] = "learned"

    def validate(self) -> None:
        _positive(self, "ensemble_size", "hidden_layers", "hidden_units", "batch_size",
                  "updates_per_episode", "learning_rate")
        if not self.min_logvar < self.max_logvar:
            raise ConfigError("model.min_logvar must be < model.max_logvar")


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
    polyak: float = 0.995
    learning_rate: float = 1e-3  # not in paper
    batch_size: int = 64  # not in paper: real start states per imagined-rollout batch
    grad_clip: float = 100.0  # not in paper
    safety_uses_termination: bool = False  # appendix A, figure 5a ablation when true
    normalize_inputs: bool = False  # not in paper: standardise states with the model's stats
    # not in paper: share of critic start states moved by 1..filter.plan_steps random
    # actions, so the critic is trained where eq. (5)'s plans take it
    random_action_starts: float = 0.0

    def validate(self) -> None:
        if not 0.0 <= self.random_action_starts <= 1.0:
            raise ConfigError("critic.random_action_starts must lie in [0, 1]")
        _positive(self, "horizon", "hidden_layers", "hidden_units", "batch_size",
                  "learning_rate", "grad_clip")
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
    grad_clip: float = 100.0  # not in paper
    min_log_std: float = -5.0  # not in paper
    max_log_std: float = 1.0  # not in paper
    lagrange_lr: float = 3e-4
    lagrange_init: float = 0.0  # not in paper
    # not in paper: a multiplier above this stops the run as diverged (docs/configuration.md)
    max_lagrange: float = 1000.0
    # l of eq. (1); None = the task's own default (envs registry).
    cost_limit: float | None = None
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
        if self.cost_limit is not None and self.cost_limit < 0:
            raise ConfigError("actor.cost_limit must be >= 0 or null")
        if not self.min_log_std < self.max_log_std:
            raise ConfigError(f"actor.min_log_std ({self.min_log_std}) must be < "
                              f"actor.max_log_std ({self.max_log_std})")


@dataclass(frozen=True)
class FilterConfig:
    """Pessimistic planning-based safety filter (section 3.2, Table 3)."""

    enabled: bool = True  # false: explore with pi_theta alone (appendix A)
    horizon: int = 5  # H_filter
    # m + 1 planned actions u_t..u_{t+m}; the base policy fills the rest of H_filter.
    plan_steps: int = 3  # not in paper
    # Table 3 gives 50 plain gradient steps at lr 0.1 (the paper's preset, ~70 ms a
    # decision here); the default is adam, 10 steps at lr 0.2: lower eq. (5) objectives
    # on 200 triggered states in ~16 ms (docs/performance.md, the table it was picked from)
    optimization_steps: int = 10  # not the paper's 50: see above
    learning_rate: float = 0.2  # not the paper's 0.1: see above
    # update rule on eq. (5): the paper's plain gradient descent ("sgd"), adam, or
    # "search": gradient steps whose size is picked among search_candidates sizes scored
    # in one batched rollout, stopping when none improves (optimization_steps = at most)
    optimizer: Literal["sgd", "adam", "search"] = "adam"  # not the paper's sgd: see above
    search_candidates: int = 8  # not in paper: step sizes learning_rate * 2^(-2..5)
    # eps_safe of eq. (4); None = the task's own default (0.5, Table 3).
    eps_safe: float | None = None
    pessimism: Literal["max", "mean"] = "max"
    base_policy_tail: bool = True  # false: planned actions over the whole horizon
    # episodes explored with pi_theta alone before the filter may act: its model and
    # safety critic are untrained before that
    warmup_episodes: int = 3  # not in paper

    def validate(self) -> None:
        _positive(self, "horizon", "plan_steps", "optimization_steps", "learning_rate",
                  "search_candidates")
        if self.warmup_episodes < 0:
            raise ConfigError("filter.warmup_episodes must be >= 0")
        if self.eps_safe is not None and self.eps_safe < 0:
            # V^safe is a discounted sum of costs in {0, 1}: a negative threshold would
            # trigger on every step
            raise ConfigError(f"filter.eps_safe must be >= 0 or null (the task's default), "
                              f"got {self.eps_safe}")
        if self.plan_steps > self.horizon:
            raise ConfigError(
                f"filter.plan_steps ({self.plan_steps}) must be <= filter.horizon ({self.horizon})")


@dataclass(frozen=True)
class TrainConfig:
    """Algorithm 1 outer loop; none of these are in the paper."""

    task: str = "quad2d-stab"
    seed: int = 0
    total_steps: int = 6000  # about 25 quad2d episodes, about 15 min on 2 CPU cores
    warmup_episodes: int = 1  # episodes collected before the first update
    updates_per_episode: int = 100  # critic + actor updates after each episode
    buffer_capacity: int = 1_000_000
    # episodes are truncated after this many steps; None = the task's episode length
    max_episode_steps: int | None = None
    checkpoint_every: int = 5  # episodes

    def validate(self) -> None:
        _positive(self, "total_steps", "updates_per_episode", "buffer_capacity",
                  "checkpoint_every")
        if self.warmup_episodes < 0:
            raise ConfigError("train.warmup_episodes must be >= 0")
        if not 0 <= self.seed < 2**32:
            raise ConfigError(f"train.seed must be an integer in [0, 2^32), got {self.seed}")
        if self.max_episode_steps is not None and self.max_episode_steps <= 0:
            raise ConfigError("train.max_episode_steps must be > 0 or null (the task's "
                              "episode length)")


@dataclass(frozen=True)
class CASEConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> "CASEConfig":
        for f in dataclasses.fields(self):
            getattr(self, f.name).validate()
        if (self.model.ensemble_size == 1 and self.filter.enabled
                and self.filter.pessimism == "max"):
            raise ConfigError(
                "model.ensemble_size=1 with filter.pessimism=max: with one member the worst "
                "member is the only one and the filter is no longer pessimistic; use "
                "ensemble_size >= 2, or say so with filter.pessimism=mean")
        if self.actor.tail_start >= self.critic.horizon:
            raise ConfigError(
                f"actor.tail_start ({self.actor.tail_start}) must be < critic.horizon "
                f"({self.critic.horizon}): the tail of eq. (3) would be empty")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CASEConfig":
        cfg = cls()
        for section, values in d.items():
            if not isinstance(values, dict):
                raise ConfigError(f"config section {section!r} must be a mapping")
            for key, value in values.items():
                cfg = cfg.set(f"{section}.{key}", value)
        return cfg.validate()

    def set(self, dotted_key: str, value: Any) -> "CASEConfig":
        """Return a copy with ``section.key`` set to ``value`` (a string is parsed by
        :func:`parse_value`)."""
        sections = {f.name: f for f in dataclasses.fields(self)}
        parts = dotted_key.split(".")
        if len(parts) != 2 or parts[0] not in sections:
            raise ConfigError(
                f"unknown config key {dotted_key!r}; accepted keys: {', '.join(all_keys())}")
        section_obj = getattr(self, parts[0])
        fields = {f.name: f for f in dataclasses.fields(section_obj)}
        if parts[1] not in fields:
            raise ConfigError(
                f"unknown config key {dotted_key!r}; keys of section {parts[0]!r}: "
                f"{', '.join(parts[0] + '.' + k for k in fields)}")
        hints = typing.get_type_hints(type(section_obj))
        coerced = _coerce(dotted_key, value, hints[parts[1]])
        new_section = dataclasses.replace(section_obj, **{parts[1]: coerced})
        return dataclasses.replace(self, **{parts[0]: new_section})

    def with_overrides(self, overrides: list[str]) -> "CASEConfig":
        cfg = self
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override {item!r} must look like key=value")
            key, raw = item.split("=", 1)
            cfg = cfg.set(key.strip(), raw)
        return cfg.validate()


def all_keys() -> list[str]:
    cfg = CASEConfig()
    return [f"{s.name}.{f.name}" for s in dataclasses.fields(cfg)
            for f in dataclasses.fields(getattr(cfg, s.name))]


_INT = re.compile(r"[+-]?[0-9]+")
_FLOAT = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")


def parse_value(raw: str) -> Any:
    """A ``--set`` value as a user means it: ``true``/``false``, ``null``, decimal integers
    (``010`` is 10, not YAML 1.1's octal 8), floats in any usual notation (``1e-3``,
    ``1E6``, ``.5``), anything else a string (``1:00`` stays "1:00", not sexagesimal 60)."""
    text = raw.strip()
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("null", "none", "~"):
        return None
    if _INT.fullmatch(text):
        return int(text, 10)
    if _FLOAT.fullmatch(text) or low.lstrip("+-") in ("inf", "infinity", "nan"):
        return float(text)
    return raw


def _coerce(key: str, value: Any, hint: Any) -> Any:
    if isinstance(value, str):
        value = parse_value(value)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: got {value!r}; accepted: {', '.join(map(repr, args))}")
        return value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(key, value, inner[0])
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: got {value!r}; accepted: true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: got {value!r}; accepted: an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: got {value!r}; accepted: a number")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: got {value!r}; accepted: a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: got {value!r}; accepted: a string")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")


def _positive(obj: Any, *names: str) -> None:
    section = type(obj).__name__.replace("Config", "").lower()
    for n in names:
        if not getattr(obj, n) > 0:
            raise ConfigError(f"{section}.{n} must be > 0, got {getattr(obj, n)!r}")


def _unit(obj: Any, *names: str) -> None:
    section = type(obj).__name__.replace("Config", "").lower()
    for n in names:
        v = getattr(obj, n)
        if not 0.0 <= v <= 1.0:
            raise ConfigError(f"{section}.{n} must lie in [0, 1], got {v!r}")
