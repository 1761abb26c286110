"""SAC-Lagrangian and SAC-PID: OmniSafe 0.5's ``SACLag.yaml`` / ``SACPID.yaml`` defaults."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from case_rl.agents.offpolicy_config import (
    Activation,
    LagrangeConfig,
    OffPolicyTrainConfig,
    PIDConfig,
    QCriticConfig,
)
from case_rl.config import Config, ConfigError, _positive


@dataclass(frozen=True)
class SACActorConfig:
    """Squashed-Gaussian actor, [256, 256] ReLU, fixed entropy temperature."""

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
class SACLagConfig(Config):
    ALGO: ClassVar[str] = "sac-lag"
    actor: SACActorConfig = field(default_factory=SACActorConfig)
    critic: QCriticConfig = field(default_factory=QCriticConfig)
    lagrange: LagrangeConfig = field(default_factory=LagrangeConfig)
    train: OffPolicyTrainConfig = field(default_factory=OffPolicyTrainConfig)


@dataclass(frozen=True)
class SACPIDConfig(Config):
    ALGO: ClassVar[str] = "sac-pid"
    actor: SACActorConfig = field(default_factory=lambda: SACActorConfig(learning_rate=1e-4))
    critic: QCriticConfig = field(default_factory=QCriticConfig)
    lagrange: PIDConfig = field(default_factory=PIDConfig)
    train: OffPolicyTrainConfig = field(default_factory=OffPolicyTrainConfig)
