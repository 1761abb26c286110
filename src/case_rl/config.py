"""Configuration machinery and the sections algorithms share.

An algorithm's config (``agents/<algo>/config.py``) is a frozen :class:`Config` of
sections; the ensemble model, the safety filter and the episode loop are shared here.
CASE's defaults are the paper's Table 3. Values the paper does not give are marked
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
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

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
    # not in paper: None = updates_per_episode NLL steps after every episode; a number r =
    # r steps per env step collected, run in whole chunks (models/training.py). CASE
    # defaults to 1.0: 100 a 1 000-step episode left the model unfitted on every paper task
    # (docs/configuration.md, model.updates_per_step)
    updates_per_step: float | None = None
    # not in paper: n = stop a phase's NLL steps once no member's held-out NLL (on the
    # rows its bootstrap left out) improved for n chunks of 50 steps, and keep each
    # member's best snapshot, the phase's start included (PETS and MBPO stop on a held-out
    # split); updates_per_step stays the cap. None = every owed step, the last weights
    # (docs/configuration.md, model.early_stopping_patience)
    early_stopping_patience: int | None = None
    holdout_rows: int = 1024  # not in paper: held-out rows per member for that test
    min_logvar: float = -10.0  # not in paper: soft lower bound of the learned log-variance
    max_logvar: float = 0.5  # not in paper: soft upper bound of the learned log-variance
    weight_decay: float = 1e-5  # not in paper
    # not in paper: beta > 0 = train on the beta-NLL (each Gaussian term weighted by its
    # variance**beta, no gradient through the weight; 1 = the means by squared error, the
    # variances still learned); 0 = the plain NLL (docs/configuration.md, model.nll_beta)
    nll_beta: float = 0.0
    # not in paper: "learned" = the cost head's P(I(s') = 1) in imagination (the paper);
    # "known" = the task's own cost function of the state (TaskSpec.state_cost)
    cost_source: Literal["learned", "known"] = "learned"
    # not in paper: 0 = the paper's heads for cost I and termination d on the dynamics
    # network; n > 0 = each member's own n-hidden-layer classifier for them. Shared heads
    # learn a near-deterministic task's cost slowly (rwrl-cartpole); CASE's default is 2,
    # the model-based baselines keep 0 (docs/configuration.md, model.classifier_layers)
    classifier_layers: int = 0
    # not in paper: what that own classifier reads. "state_action" = (s, a), as the heads;
    # "next_state" = the next state s' alone (the true s' in training, the predicted mean
    # in imagination): the paper's cost is I(s'), a function of the state, and a classifier
    # of s' cannot call every action unsafe when the data hold safe states (rwrl-quadruped,
    # docs/configuration.md, model.classifier_input)
    classifier_input: Literal["state_action", "next_state"] = "state_action"
    # not in paper: K > 1 adds to the NLL each member's K-step open-loop error on windows
    # of K real steps of one episode (models/dynamics.open_loop_loss); 1 = the NLL alone.
    # Members fitted by one-step NLL all under-predicted the quadruped's leg drift by half
    # (docs/configuration.md, model.rollout_horizon)
    rollout_horizon: int = 1
    rollout_batch: int = 64  # not in paper: windows per member per model step

    def validate(self) -> None:
        _positive(self, "ensemble_size", "hidden_layers", "hidden_units", "batch_size",
                  "updates_per_episode", "learning_rate", "rollout_horizon", "rollout_batch")
        if not 0 <= self.nll_beta <= 1:
            raise ConfigError(f"model.nll_beta must be in [0, 1] (0 = the plain NLL, 1 = "
                              f"squared-error means), got {self.nll_beta}")
        if self.updates_per_step is not None and not self.updates_per_step > 0:
            raise ConfigError("model.updates_per_step must be > 0, or null for "
                              "model.updates_per_episode after every episode")
        if self.classifier_layers < 0:
            raise ConfigError("model.classifier_layers must be >= 0 (0 = cost and "
                              "termination heads on the dynamics network)")
        if self.classifier_input == "next_state" and self.classifier_layers == 0:
            raise ConfigError("model.classifier_input=next_state needs the classifier's own "
                              "network: set model.classifier_layers >= 1 (0 = the heads on "
                              "the dynamics network, which read (s, a))")
        _positive(self, "holdout_rows")
        if self.early_stopping_patience is not None and self.early_stopping_patience < 1:
            raise ConfigError("model.early_stopping_patience must be >= 1 (chunks of 50 "
                              "model steps without a held-out gain), or null for every "
                              "owed step")
        if not self.min_logvar < self.max_logvar:
            raise ConfigError("model.min_logvar must be < model.max_logvar")


# TD-MPC2's seed budget: max(1 000 steps, 5 episodes) (train.random_steps "task", "episodes")
SEED_MIN_STEPS, SEED_EPISODES = 1000, 5


@dataclass(frozen=True)
class TrainConfig:
    """The episode loop every algorithm shares (task, seed, budget, buffer, checkpoints);
    none of these are in the paper. An algorithm adds its own keys in a subclass."""

    task: str = "quad2d-stab"
    seed: int = 0
    total_steps: int = 6000  # about 25 quad2d episodes, about 15 min on 2 CPU cores
    warmup_episodes: int = 1  # episodes collected before the first update
    buffer_capacity: int = 1_000_000
    # episodes are truncated after this many steps; None = the task's episode length
    max_episode_steps: int | None = None
    # the preset a run was started with (case-rl train --algo PRESET, sweep), recorded so
    # that a run directory says it; None = the algorithm's own defaults
    preset: str | None = None
    checkpoint_every: int = 5  # episodes
    # episodes begun before this many env steps act with uniform random actions on the
    # whole box (PETS', MBPO's and TD-MPC2's seed data), whatever the algorithm; 0 = the
    # agent's own actions from the first step. The baselines' OmniSafe warm-up is their
    # own train.start_learning_steps, which also holds back their updates. "task" =
    # TD-MPC2's seed budget, max(1 000, 5 episode lengths) (seed_steps, below);
    # "episodes" = at least 5 episodes and 1 000 steps, as the task runs them (seeding)
    random_steps: int | Literal["task", "episodes"] = 0
    # half-width of the seed episodes' uniform actions, in the normalised box: 1 = the
    # whole box; smaller keeps the seed data's joint speeds down (uniform actions over the
    # whole box break walker's joint-velocity limit on ~18 % of the steps, half of it on
    # ~0.2 %; docs/configuration.md, train.random_action_range)
    random_action_range: float = 1.0
    # seeding ends early after the first seed episode that violates on more than this
    # share of its steps (a task whose random actions break its constraints, cartpole's
    # slider: more seeds would only add violations); None = seed to train.random_steps
    random_stop_rate: float | None = None

    def validate(self) -> None:
        _positive(self, "total_steps", "buffer_capacity", "checkpoint_every")
        if self.random_steps not in ("task", "episodes") and self.random_steps < 0:
            raise ConfigError(f"train.random_steps must be >= 0, 'task' (max(1000, 5 "
                              f"episode lengths)) or 'episodes' (at least 5 episodes and "
                              f"1000 steps), got {self.random_steps}")
        if not 0.0 < self.random_action_range <= 1.0:
            raise ConfigError(f"train.random_action_range must lie in (0, 1] (the seed "
                              f"actions' half-width in the normalised box [-1, 1]), got "
                              f"{self.random_action_range}")
        if self.random_stop_rate is not None and not 0.0 <= self.random_stop_rate < 1.0:
            raise ConfigError(f"train.random_stop_rate must lie in [0, 1) (a seed "
                              f"episode's share of violating steps that ends seeding) or be "
                              f"null (seed to train.random_steps), got {self.random_stop_rate}")
        if self.warmup_episodes < 0:
            raise ConfigError("train.warmup_episodes must be >= 0")
        if not 0 <= self.seed < 2**32:
            raise ConfigError(f"train.seed must be an integer in [0, 2^32), got {self.seed}")
        if self.max_episode_steps is not None and self.max_episode_steps <= 0:
            raise ConfigError("train.max_episode_steps must be > 0 or null (the task's "
                              "episode length)")

    def seeding(self, env_steps: int, episodes: int, episode_steps: int) -> bool:
        """Whether the episode begun after ``env_steps`` steps and ``episodes`` episodes is
        a seed one. "episodes": until both SEED_EPISODES episodes and SEED_MIN_STEPS steps
        are done, so a task whose episodes end early (a fall) seeds 1 000 steps, not
        5 x its cap; otherwise before ``seed_steps``."""
        if self.random_steps == "episodes":
            return env_steps < SEED_MIN_STEPS or episodes < SEED_EPISODES
        return env_steps < self.seed_steps(episode_steps)

    def seed_steps(self, episode_steps: int) -> int:
        """The env steps of seed episodes: ``random_steps``, or for "task" TD-MPC2's
        max(1 000, 5 x the episode length), the episode length as this run caps it.
        "episodes" has no step count of its own (``seeding`` decides per episode)."""
        if self.random_steps == "episodes":
            raise ValueError("train.random_steps=episodes is decided per episode: use "
                             "TrainConfig.seeding")
        if self.random_steps != "task":
            return self.random_steps
        return max(SEED_MIN_STEPS, SEED_EPISODES * (self.max_episode_steps or episode_steps))


class Config:
    """Base of an algorithm's configuration: a frozen dataclass whose fields are sections
    (frozen dataclasses with ``validate()``). ``ALGO`` names the algorithm; ``to_dict``
    records it so that a run directory says which algorithm wrote it."""

    ALGO: ClassVar[str] = ""

    def validate(self):
        for f in dataclasses.fields(self):
            getattr(self, f.name).validate()
        self.check()
        return self

    def check(self) -> None:
        """Rules across sections (an algorithm overrides this)."""

    def for_task(self, spec) -> Config:
        """The config with the values it derives from the task (``spec``, a TaskSpec)
        filled in; an algorithm that derives none returns itself."""
        return self

    def to_dict(self) -> dict[str, Any]:
        return {"algo": self.ALGO, **dataclasses.asdict(self)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def differences(self, saved: dict[str, Any], ignore=("train.total_steps",)) -> dict:
        """``{"section.key": (saved value, this config's value)}`` for every key where the
        config ``saved`` (a ``to_dict()``) differs from this one, the algorithm included;
        ``ignore``: keys that may differ (a run's budget may grow). Keys ``saved`` lacks
        (added to case-rl after it was written) take their defaults and are not compared."""
        current = json.loads(json.dumps(self.to_dict()))  # as config.json holds it
        out = {}
        if saved.get("algo", "case") != current["algo"]:
            out["algo"] = (saved.get("algo", "case"), current["algo"])
        for section in sorted(saved):
            if section == "algo":
                continue
            old, new = saved[section], current.get(section)
            if not (isinstance(old, dict) and isinstance(new, dict)):
                out[section] = (old, new)
                continue
            for k in sorted(old):
                key = f"{section}.{k}"
                if key not in ignore and old.get(k) != new.get(k):
                    out[key] = (old.get(k), new.get(k))
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        d = dict(d)
        algo = d.pop("algo", cls.ALGO)  # a run written before algorithms were named: CASE
        if algo != cls.ALGO:
            raise ConfigError(f"config of algorithm {algo!r} given to {cls.ALGO!r}")
        cfg = cls()
        for section, values in d.items():
            if not isinstance(values, dict):
                raise ConfigError(f"config section {section!r} must be a mapping")
            for key, value in values.items():
                cfg = cfg.set(f"{section}.{key}", value)
        return cfg.validate()

    @classmethod
    def keys(cls) -> list[str]:
        cfg = cls()
        return [f"{s.name}.{f.name}" for s in dataclasses.fields(cfg)
                for f in dataclasses.fields(getattr(cfg, s.name))]

    def set(self, dotted_key: str, value: Any):
        """Return a copy with ``section.key`` set to ``value`` (a string is parsed by
        :func:`parse_value`)."""
        sections = {f.name: f for f in dataclasses.fields(self)}
        parts = dotted_key.split(".")
        if len(parts) != 2 or parts[0] not in sections:
            raise ConfigError(f"unknown config key {dotted_key!r} for algorithm {self.ALGO!r}; "
                              f"accepted keys: {', '.join(self.keys())}")
        section_obj = getattr(self, parts[0])
        fields = {f.name: f for f in dataclasses.fields(section_obj)}
        if parts[1] not in fields:
            raise ConfigError(
                f"unknown config key {dotted_key!r} for algorithm {self.ALGO!r}; keys of "
                f"section {parts[0]!r}: {', '.join(parts[0] + '.' + k for k in fields)}")
        hints = typing.get_type_hints(type(section_obj))
        coerced = _coerce(dotted_key, value, hints[parts[1]])
        new_section = dataclasses.replace(section_obj, **{parts[1]: coerced})
        return dataclasses.replace(self, **{parts[0]: new_section})

    def with_overrides(self, overrides):
        cfg = self
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override {item!r} must look like key=value")
            key, raw = item.split("=", 1)
            cfg = cfg.set(key.strip(), raw)
        return cfg.validate()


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
        errors = []
        for hint_i in inner:  # e.g. float | Literal["task"]: the first that accepts it
            try:
                return _coerce(key, value, hint_i)
            except ConfigError as e:
                errors.append(str(e).split("accepted: ", 1)[-1])
        if len(errors) == 1:
            raise ConfigError(f"{key}: got {value!r}; accepted: {errors[0]}")
        none = " or null" if type(None) in args else ""
        raise ConfigError(f"{key}: got {value!r}; accepted: {', or '.join(errors)}{none}")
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
    section = _section(obj)
    for n in names:
        if not getattr(obj, n) > 0:
            raise ConfigError(f"{section}.{n} must be > 0, got {getattr(obj, n)!r}")


def _unit(obj: Any, *names: str) -> None:
    section = _section(obj)
    for n in names:
        v = getattr(obj, n)
        if not 0.0 <= v <= 1.0:
            raise ConfigError(f"{section}.{n} must lie in [0, 1], got {v!r}")


def _section(obj: Any) -> str:
    """A section's name in dotted keys: ``_SECTION`` if it sets one, else its class name."""
    return getattr(type(obj), "_SECTION", None) or type(obj).__name__.replace(
        "Config", "").lower()
