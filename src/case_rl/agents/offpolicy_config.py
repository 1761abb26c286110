"""Config sections the four model-free Lagrangian baselines share (OmniSafe 0.5 defaults,
``configs/off-policy/{SAC,TD3}{Lag,PID}.yaml``). Values OmniSafe does not fix, and the two
defaults changed for this machine's budgets (``train.start_learning_steps``,
``lagrange.warmup_steps``), are marked and explained in docs/configuration.md."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from case_rl.config import ConfigError, TrainConfig, _positive, _unit

Activation = Literal["relu", "softsign", "tanh", "silu"]


@dataclass(frozen=True)
class SACActorConfig:
    """Squashed-Gaussian actor, [256, 256] ReLU, fixed entropy temperature (SAC-Lag/PID and
    the SAC inside LOOP and Recovery RL)."""

    _SECTION: ClassVar[str] = "actor"
    hidden_layers: int = 2
    hidden_units: int = 256
    activation: Activation = "relu"
    learning_rate: float = 3e-4  # SACPID.yaml: 1e-4 (SACPIDConfig)
    alpha: float = 0.2  # entropy temperature (OmniSafe: auto_alpha off)
    min_log_std: float = -20.0
    max_log_std: float = 2.0
    normalize_inputs: bool = False  # OmniSafe: obs_normalize off

    def validate(self) -> None:
        _positive(self, "hidden_layers", "hidden_units", "learning_rate")
        if self.alpha < 0:
            raise ConfigError("actor.alpha must be >= 0")
        if not self.min_log_std < self.max_log_std:
            raise ConfigError("actor.min_log_std must be < actor.max_log_std")


@dataclass(frozen=True)
class QCriticConfig:
    """Clipped double-Q reward critics and a cost critic, [256, 256] ReLU."""

    _SECTION: ClassVar[str] = "critic"
    hidden_layers: int = 2
    hidden_units: int = 256
    activation: Activation = "relu"
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005  # OmniSafe's polyak: the online weights' share of each target update
    batch_size: int = 256
    grad_clip: float = 40.0  # max_grad_norm
    policy_delay: int = 2  # actor + target updates every policy_delay critic updates

    def validate(self) -> None:
        _positive(self, "hidden_layers", "hidden_units", "learning_rate", "batch_size",
                  "grad_clip", "policy_delay")
        _unit(self, "gamma", "tau")


@dataclass(frozen=True)
class LagrangeConfig:
    """Gradient Lagrangian: Adam on lambda (OmniSafe's ``Lagrange``)."""

    _SECTION: ClassVar[str] = "lagrange"
    cost_limit: float = 25.0  # per 1 000 env steps, scaled to the task's episode length
    multiplier_init: float = 0.001
    learning_rate: float = 1e-5
    upper_bound: float | None = None
    # not OmniSafe's: it updates lambda only after 100 epochs x 2 000 steps (200 000 env
    # steps), more than this machine's budgets; set 200000 for its behaviour
    warmup_steps: int = 0
    window: int = 10  # J_c = mean cost of the last `window` episodes (OmniSafe window_lens)

    def validate(self) -> None:
        _positive(self, "learning_rate", "window")
        if self.cost_limit < 0 or self.multiplier_init < 0 or self.warmup_steps < 0:
            raise ConfigError("lagrange.cost_limit, multiplier_init and warmup_steps must "
                              "be >= 0")
        if self.upper_bound is not None and self.upper_bound < self.multiplier_init:
            raise ConfigError("lagrange.upper_bound must be >= lagrange.multiplier_init")


@dataclass(frozen=True)
class PIDConfig:
    """PID Lagrangian (Stooke et al. 2020; OmniSafe's ``PIDLagrangian``)."""

    _SECTION: ClassVar[str] = "lagrange"
    cost_limit: float = 25.0  # per 1 000 env steps, scaled to the task's episode length
    multiplier_init: float = 0.001
    kp: float = 1e-6
    ki: float = 1e-7
    kd: float = 1e-7
    d_delay: int = 10
    ema_p: float = 0.95
    ema_d: float = 0.95
    sum_norm: bool = True
    diff_norm: bool = False
    penalty_max: float = 100.0
    warmup_steps: int = 0  # as LagrangeConfig.warmup_steps (OmniSafe: 200000)
    window: int = 10

    def validate(self) -> None:
        _positive(self, "d_delay", "window", "penalty_max")
        _unit(self, "ema_p", "ema_d")
        if min(self.cost_limit, self.multiplier_init, self.kp, self.ki, self.kd,
               self.warmup_steps) < 0:
            raise ConfigError("lagrange.cost_limit, multiplier_init, kp, ki, kd and "
                              "warmup_steps must be >= 0")


@dataclass(frozen=True)
class OffPolicyTrainConfig(TrainConfig):
    """The shared loop plus when and how often the baselines learn."""

    _SECTION: ClassVar[str] = "train"
    updates_per_step: float = 1.0  # gradient updates per env step (OmniSafe: 1)
    # not OmniSafe's 10 000 (SAC) / 25 000 (TD3): uniform random actions, no updates, for
    # this many env steps (rounded up to whole episodes); set it for OmniSafe's behaviour
    start_learning_steps: int = 1000

    def validate(self) -> None:
        super().validate()
        _positive(self, "updates_per_step")
        if self.start_learning_steps < 0:
            raise ConfigError("train.start_learning_steps must be >= 0")
        if self.warmup_episodes > 1:
            # these agents count env steps and episode costs in update(): every episode
            # must reach it; their warm-up is train.start_learning_steps
            raise ConfigError(f"train.warmup_episodes must be 0 or 1 for this algorithm, got "
                              f"{self.warmup_episodes}; delay learning with "
                              "train.start_learning_steps instead")
