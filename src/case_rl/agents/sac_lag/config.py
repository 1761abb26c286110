"""SAC-Lagrangian and SAC-PID: OmniSafe 0.5's ``SACLag.yaml`` / ``SACPID.yaml`` defaults."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from case_rl.agents.offpolicy_config import (
    LagrangeConfig,
    OffPolicyTrainConfig,
    PIDConfig,
    QCriticConfig,
    SACActorConfig,
)
from case_rl.config import Config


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
