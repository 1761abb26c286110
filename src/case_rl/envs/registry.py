"""Task registry: ``make(name)`` gives a Gymnasium env with ``info["cost"]`` on every step."""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from case_rl.envs.adapters import CostChecked, adapt
from case_rl.errors import TaskError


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
    # whether an episode can end before its time limit (a fall, leaving an envelope); the
    # filter's termination-aware default reads it (filter.terminal_value="task"). A user's
    # env is taken to: one that never terminates teaches the termination head P(d) ~ 0
    terminates: bool = True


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
