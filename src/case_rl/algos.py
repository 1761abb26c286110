"""The algorithms case-rl trains, by name: one entry per method, nothing else to edit.

``case-rl train --algo NAME``, ``case-rl algos``, ``case-rl sweep --algos`` and every
command that reads a run directory (its ``config.json`` names the algorithm) go through
this table. ``PRESETS`` are named settings of an algorithm: the paper's ablations of CASE
(appendix A) and planner budgets.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

from case_rl.config import Config, ConfigError

if TYPE_CHECKING:  # annotations only: the registry imports no agent or env code
    from case_rl.agents.base import Agent
    from case_rl.envs.registry import TaskSpec


@dataclass(frozen=True)
class Algorithm:
    name: str
    summary: str
    source: str  # the paper it comes from
    config: str  # "module:Class" of its Config (imported when used)
    agent: str  # "module:function" (cfg, obs_dim, act_dim, spec) -> Agent

    def config_class(self) -> type[Config]:
        return _load(self.config)

    def make_agent(self, cfg: Config, obs_dim: int, act_dim: int, spec: TaskSpec) -> Agent:
        return _load(self.agent)(cfg, obs_dim, act_dim, spec)


def _load(path: str):
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in [
    Algorithm("case", "constrained model-based actor-critic + pessimistic safety filter",
              "Exploring Under Constraints with Model-Based Actor-Critic and Safety "
              "Filters, Algorithm 1",
              "case_rl.agents.case.config:CASEConfig", "case_rl.agents.case.agent:make_agent"),
    Algorithm("sac-lag", "SAC + cost critic, Lagrange multiplier by gradient (Adam)",
              "Haarnoja et al. 2018; OmniSafe 0.5 SACLag",
              "case_rl.agents.sac_lag.config:SACLagConfig",
              "case_rl.agents.sac_lag.agent:make_agent"),
    Algorithm("sac-pid", "SAC + cost critic, PID Lagrange multiplier",
              "Stooke, Achiam, Abbeel 2020; OmniSafe 0.5 SACPID",
              "case_rl.agents.sac_lag.config:SACPIDConfig",
              "case_rl.agents.sac_lag.agent:make_agent"),
    Algorithm("td3-lag", "TD3 + cost critic, Lagrange multiplier by gradient (Adam)",
              "Fujimoto et al. 2018; OmniSafe 0.5 TD3Lag",
              "case_rl.agents.td3_lag.config:TD3LagConfig",
              "case_rl.agents.td3_lag.agent:make_agent"),
    Algorithm("td3-pid", "TD3 + cost critic, PID Lagrange multiplier",
              "Stooke, Achiam, Abbeel 2020; OmniSafe 0.5 TD3PID",
              "case_rl.agents.td3_lag.config:TD3PIDConfig",
              "case_rl.agents.td3_lag.agent:make_agent"),
    Algorithm("loop", "ARC planner over an ensemble model + SAC terminal value (no constraint)",
              "Sikchi, Zhou, Held, CoRL 2021 (LOOP)",
              "case_rl.agents.loop.config:LOOPConfig", "case_rl.agents.loop.agent:make_agent"),
    Algorithm("safe-loop", "LOOP whose ARC keeps only plans within a cost limit",
              "Sikchi et al. 2021; OmniSafe 0.5 SafeLOOP",
              "case_rl.agents.loop.config:SafeLOOPConfig", "case_rl.agents.loop.agent:make_agent"),
    Algorithm("recovery-rl", "SAC task policy; Q_risk trigger; CEM recovery over the model",
              "Thananjeyan et al., RA-L 2021 (model-based variant)",
              "case_rl.agents.recovery_rl.config:RecoveryRLConfig",
              "case_rl.agents.recovery_rl.agent:make_agent"),
]}

# sweep name -> (algorithm, overrides)
PRESETS: dict[str, tuple[str, list[str]]] = {
    "case-nofilter": ("case", ["filter.enabled=false"]),
    "case-mean": ("case", ["filter.pessimism=mean"]),
    "case-notail": ("case", ["filter.base_policy_tail=false"]),
    "case-safety-termination": ("case", ["critic.safety_uses_termination=true"]),
    # Table 3 as printed: its Polyak factor and lambda step (the defaults are 0.95 and 3e-3),
    # its filter optimiser (50 plain gradient steps at lr 0.1, the default too, pinned here
    # so that the preset stays Table 3); where the paper is silent, the settings case-rl
    # used before its defaults carried across tasks: 100 model steps and 100 update pairs
    # per episode, the shared cost and termination heads, the filter armed after its
    # fixed warm-up, termination ignored by the filter (docs/configuration.md)
    "case-paper": ("case", ["critic.polyak=0.995", "actor.lagrange_lr=0.0003",
                            "filter.optimizer=sgd", "filter.optimization_steps=50",
                            "filter.learning_rate=0.1", "model.updates_per_step=null",
                            "train.updates_per_step=null", "model.classifier_layers=0",
                            "filter.arming=episodes", "filter.terminal_value=null"]),
    # the paper's "LOOP" (Table 1): its planner budget tuned down from the original
    # ("LOOP Slow" = safe-loop at its defaults, OmniSafe's budget)
    "safe-loop-reduced": ("safe-loop", ["planner.iterations=2", "planner.samples=50"]),
    "loop-reduced": ("loop", ["planner.iterations=2", "planner.samples=50"]),
}


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; accepted: {', '.join(ALGORITHMS)} "
                          "(see 'case-rl algos')")
    return ALGORITHMS[name]


def resolve(name: str) -> tuple[str, list[str]]:
    """An algorithm or a preset name -> (algorithm, its overrides)."""
    if name in PRESETS:
        return PRESETS[name]
    if name in ALGORITHMS:
        return name, []
    raise ConfigError(f"unknown algorithm or preset {name!r}; algorithms: "
                      f"{', '.join(ALGORITHMS)}; presets: {', '.join(PRESETS)}")


def default_config(name: str = "case") -> Config:
    return get_algorithm(name).config_class()()


def config_from_dict(d: dict) -> Config:
    """The config of a run directory's ``config.json`` (``algo`` names its algorithm; a run
    written before the key existed is CASE's)."""
    if not isinstance(d, dict):
        raise ConfigError("a config must be a JSON object of sections")
    return get_algorithm(d.get("algo", "case")).config_class().from_dict(d)


def build_agent(cfg: Config, obs_dim: int, act_dim: int, spec: TaskSpec) -> Agent:
    return get_algorithm(cfg.ALGO).make_agent(cfg, obs_dim, act_dim, spec)
