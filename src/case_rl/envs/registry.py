"""Task registry: ``make(name)`` gives a Gymnasium env with ``info["cost"]`` on every step."""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from case_rl.errors import EnvError, MissingCostError, TaskError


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
        raise TaskError(f"task {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec


def task_names() -> list[str]:
    return sorted(_REGISTRY)


def get_spec(name: str) -> TaskSpec:
    """A registered task, or a user's env by import path ``package.module:make_env`` (a
    factory returning a Gymnasium env that reports ``info["cost"]``)."""
    if name not in _REGISTRY and ":" in name:
        _REGISTRY[name] = user_task(name)
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, _REGISTRY, n=3, cutoff=0.4)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        raise TaskError(f"unknown task {name!r}.{hint} Known tasks: {', '.join(task_names())}")
    return _REGISTRY[name]


USER_EPISODE_STEPS = 1000  # a user env without a TimeLimit: the episode cap it gets


def user_task(path: str, factory: Callable | None = None) -> TaskSpec:
    """A TaskSpec for a user's env factory ``module:function`` (imported here) or given.
    Its episode length is the env's own TimeLimit, else ``USER_EPISODE_STEPS`` (the
    trainer truncates there; ``train.max_episode_steps`` overrides)."""
    import importlib

    from case_rl.envs.adapters import adapt

    if factory is None:
        import os
        import sys

        module, _, attr = path.partition(":")
        if os.getcwd() not in sys.path:  # as `python -m` does: the working directory's modules
            sys.path.append(os.getcwd())
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError, ValueError) as e:
            raise TaskError(f"task {path!r}: cannot import the env factory {attr!r} from "
                            f"module {module!r} ({e}); a user task is "
                            "'package.module:function' returning a Gymnasium env") from None
    probe = factory()
    # a TimeLimit's length: from the env's spec (gymnasium.make) or the wrapper itself
    steps = getattr(getattr(probe, "spec", None), "max_episode_steps", None) or \
        getattr(probe, "_max_episode_steps", None)
    adapt(probe)  # spaces and action box checked now, before anything is written
    if hasattr(probe, "close"):
        probe.close()
    return TaskSpec(name=path, suite="user", factory=lambda **kw: adapt(factory(**kw)),
                    episode_steps=int(steps or USER_EPISODE_STEPS),
                    constraint="the env's info['cost']",
                    cost_limit=0.1)  # the registered tasks' default (envs/__init__.py)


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

    def __init__(self, env):
        from case_rl.envs.adapters import check_spaces

        check_spaces(env)
        super().__init__(env)

    def _check_obs(self, obs: np.ndarray, where: str) -> np.ndarray:
        try:
            obs = np.asarray(obs, dtype=np.float64)
        except (TypeError, ValueError):
            raise EnvError(f"{where}: the observation is not an array of numbers: "
                           f"{type(obs).__name__} {obs!r}") from None
        if obs.shape != self.observation_space.shape:
            raise EnvError(f"{where}: observation shape {obs.shape} != declared "
                             f"{self.observation_space.shape}")
        if not np.all(np.isfinite(obs)):
            raise EnvError(f"{where}: observation has NaN/inf entries: {obs}")
        if np.any(np.abs(obs) > F32_MAX):
            raise EnvError(f"{where}: observation {obs} has entries beyond float32's range "
                             f"(|x| <= {F32_MAX:.4g}); the replay buffer stores float32, "
                             "where they would become inf")
        return obs

    @staticmethod
    def _check_cost(info: dict, where: str) -> float:
        if "cost" not in info:
            raise MissingCostError(f"{where}: the env reported no info['cost']; a constrained task "
                           "must report a cost (0.0 or 1.0) every step")
        from case_rl.envs.adapters import as_number

        cost = as_number(info["cost"], f"{where}: info['cost']")
        if cost not in (0.0, 1.0):
            raise EnvError(f"{where}: info['cost'] must be 0.0 or 1.0, got {cost}")
        return cost

    def reset(self, **kwargs):
        from case_rl.envs.adapters import split_reset

        obs, info = split_reset(self.env.reset(**kwargs))
        info["cost"] = self._check_cost(info, "reset")
        return self._check_obs(obs, "reset"), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        space = self.action_space
        if a.shape != space.shape:
            raise EnvError(f"action shape {a.shape} != action space shape {space.shape}")
        if not np.all(np.isfinite(a)):
            raise EnvError(f"action has NaN/inf entries: {a}")
        if np.any(a < space.low) or np.any(a > space.high):
            raise EnvError(f"action {a} outside the action box [{space.low}, {space.high}]")
        from case_rl.envs.adapters import as_flag, as_info, as_number

        out = self.env.step(a)
        if not (isinstance(out, tuple) and len(out) == 5):
            raise EnvError("step must return Gymnasium's 5-tuple (obs, reward, terminated, "
                           f"truncated, info), got {type(out).__name__} of "
                           f"{len(out) if isinstance(out, tuple) else 1}")
        obs, reward, terminated, truncated, info = out
        info = as_info(info, "step")
        info["cost"] = self._check_cost(info, "step")
        reward = as_number(reward, "step: reward")
        terminated = as_flag(terminated, "step: terminated")
        truncated = as_flag(truncated, "step: truncated")
        if not np.isfinite(reward):
            raise EnvError(f"step: reward is not finite: {reward}")
        if abs(float(reward)) > F32_MAX:
            raise EnvError(f"step: reward {reward} is beyond float32's range (|r| <= "
                             f"{F32_MAX:.4g}); stored as float32 it would become inf")
        return self._check_obs(obs, "step"), float(reward), bool(terminated), bool(truncated), info
