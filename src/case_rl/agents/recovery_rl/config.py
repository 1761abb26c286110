"""Model-based Recovery RL (Thananjeyan et al., RA-L 2021): SAC task policy, Q_risk, and a
CEM recovery planner over the ensemble model."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from case_rl.agents.offpolicy_config import OffPolicyTrainConfig, QCriticConfig, SACActorConfig
from case_rl.config import Config, ConfigError, ModelConfig, _positive, _unit


@dataclass(frozen=True)
class RecoveryConfig:
    _SECTION: ClassVar[str] = "recovery"
    eps_risk: float = 0.3  # trigger: Q_risk(s, a) > eps_risk (original: 0.1-0.5 by task)
    gamma_risk: float = 0.7  # Q_risk's discount (original: 0.5-0.8)
    # not in the paper: episodes before recovery may act (Q_risk and the model untrained)
    warmup_episodes: int = 3
    horizon: int = 5  # CEM
    iterations: int = 5
    samples: int = 200
    elites: int = 20
    init_std: float = 0.5
    alpha: float = 0.1

    def validate(self) -> None:
        _positive(self, "horizon", "iterations", "samples", "elites", "init_std")
        _unit(self, "eps_risk", "gamma_risk", "alpha")
        if self.elites > self.samples:
            raise ConfigError("recovery.elites must be <= recovery.samples")
        if self.warmup_episodes < 0:
            raise ConfigError("recovery.warmup_episodes must be >= 0")


@dataclass(frozen=True)
class RecoveryRLConfig(Config):
    ALGO: ClassVar[str] = "recovery-rl"
    model: ModelConfig = field(default_factory=ModelConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    actor: SACActorConfig = field(default_factory=SACActorConfig)
    critic: QCriticConfig = field(default_factory=QCriticConfig)
    train: OffPolicyTrainConfig = field(default_factory=OffPolicyTrainConfig)
