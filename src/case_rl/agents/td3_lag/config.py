"""TD3-Lagrangian and TD3-PID: OmniSafe 0.5's ``TD3Lag.yaml`` / ``TD3PID.yaml`` defaults."""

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
class TD3ActorConfig:
    """Deterministic tanh actor, [256, 256] ReLU, Gaussian exploration and target noise."""

    _SECTION: ClassVar[str] = "actor"
    hidden_layers: int = 2
    hidden_units: int = 256
    activation: Activation = "relu"
    learning_rate: float = 3e-4  # TD3PID.yaml: 1e-4 (TD3PIDConfig)
    exploration_noise: float = 0.1
    target_noise: float = 0.2  # policy_noise: target policy smoothing
    target_noise_clip: float = 0.5

    def validate(self) -> None:
        _positive(self, "hidden_layers", "hidden_units", "learning_rate")
        if min(self.exploration_noise, self.target_noise, self.target_noise_clip) < 0:
            raise ConfigError("actor.exploration_noise, target_noise and target_noise_clip "
                              "must be >= 0")


@dataclass(frozen=True)
class TD3LagConfig(Config):
    ALGO: ClassVar[str] = "td3-lag"
    actor: TD3ActorConfig = field(default_factory=TD3ActorConfig)
    critic: QCriticConfig = field(default_factory=QCriticConfig)
    lagrange: LagrangeConfig = field(default_factory=LagrangeConfig)
    train: OffPolicyTrainConfig = field(default_factory=OffPolicyTrainConfig)


@dataclass(frozen=True)
class TD3PIDConfig(Config):
    ALGO: ClassVar[str] = "td3-pid"
    actor: TD3ActorConfig = field(default_factory=lambda: TD3ActorConfig(learning_rate=1e-4))
    critic: QCriticConfig = field(default_factory=QCriticConfig)
    lagrange: PIDConfig = field(default_factory=PIDConfig)
    train: OffPolicyTrainConfig = field(default_factory=OffPolicyTrainConfig)
