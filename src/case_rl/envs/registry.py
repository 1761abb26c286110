"""Task registry: ``make(name)`` gives a Gymnasium env with ``info["cost"]`` on every step."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any, Callable

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class TaskSpec:
    name: str
    suite: str
    factory: Callable[..., gym.Env]
    episode_steps: int
    constraint: str
    cost_limit: float  # l of eq. (1) in units of the gamma_safe-discounted cost return
    eps_safe: float = 0.5  # Table 3
    # I(s) as a JAX function of the observation, for tasks whose constraint is a known
    # function of the state (``model.cost_source=known``); None where it is not
    state_cost: Callable | None = None


_REGISTRY: dict[str, TaskSpec] = {}


def register(spec: TaskSpec) -> None:
    if spec.name in _REGISTRY:
        raise ValueError(f"task {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec


def task_names() -> list[str]:
    return sorted(_REGISTRY)


def get_spec(name: str) -> TaskSpec:
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, _REGISTRY, n=3, cutoff=0.4)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        raise KeyError(f"unknown task {name!r}.{hint} Known tasks: {', '.join(task_names())}")
    return _REGISTRY[name]


def make(name: str, seed: int | None = None, **options: Any) -> gym.Env:
    spec = get_spec(name)
    env = CostChecked(spec.factory(**options))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


F32_MAX = float(np.finfo(np.float32).max)


class CostChecked(gym.Wrapper):
    """Enforces the task API: finite float observations, actions inside the Box, a cost."""

    def _check_obs(self, obs: np.ndarray, where: str) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != self.observation_space.shape:
            raise ValueError(f"{where}: observation shape {obs.shape} != declared "
                             f"{self.observation_space.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError(f"{where}: observation has NaN/inf entries: {obs}")
        if np.any(np.abs(obs) > F32_MAX):
            raise ValueError(f"{where}: observation {obs} has entries beyond float32's range "
                             f"(|x| <= {F32_MAX:.4g}); the replay buffer stores float32, "
                             "where they would become inf")
        return obs

    @staticmethod
    def _check_cost(info: dict, where: str) -> float:
        if "cost" not in info:
            raise KeyError(f"{where}: the env reported no info['cost']; a constrained task "
                           "must report a cost (0.0 or 1.0) every step")
        cost = float(info["cost"])
        if cost not in (0.0, 1.0):
            raise ValueError(f"{where}: info['cost'] must be 0.0 or 1.0, got {cost}")
        return cost

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info = dict(info)
        info["cost"] = self._check_cost(info, "reset")
        return self._check_obs(obs, "reset"), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        space = self.action_space
        if a.shape != space.shape:
            raise ValueError(f"action shape {a.shape} != action space shape {space.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has NaN/inf entries: {a}")
        if np.any(a < space.low) or np.any(a > space.high):
            raise ValueError(f"action {a} outside the action box [{space.low}, {space.high}]")
        obs, reward, terminated, truncated, info = self.env.step(a)
        info = dict(info)
        info["cost"] = self._check_cost(info, "step")
        if not np.isfinite(reward):
            raise ValueError(f"step: reward is not finite: {reward}")
        if abs(float(reward)) > F32_MAX:
            raise ValueError(f"step: reward {reward} is beyond float32's range (|r| <= "
                             f"{F32_MAX:.4g}); stored as float32 it would become inf")
        return self._check_obs(obs, "step"), float(reward), bool(terminated), bool(truncated), info
