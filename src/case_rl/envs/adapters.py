"""``wrap(env)``: users' own constrained environments behind the one task API.

Accepted:
- a Gymnasium env whose ``step`` reports ``info["cost"]``;
- a Safety-Gymnasium env (``step`` returns ``obs, reward, cost, terminated, truncated,
  info``); ``safety-gymnasium`` is never a dependency of ours, its envs are duck-typed;
- a dm_env environment together with ``cost_fn(env, timestep) -> 0.0 | 1.0``.

A Gymnasium env's finite action box is rescaled to the agents' [-1, 1] (as a dm_env's
bounds are); an unbounded box is refused. Every result is a
:class:`CostChecked` env, so a wrapped env that
reports no cost, a non-binary cost, NaN observations or an action outside the box is an
error, never a silent zero or clip. A reset that reports no cost is marked unsafe
(``info["cost"] = 1.0, info["cost_unknown"] = True``): such a state is never used as a
safe start for the actor's rollouts (eq. 3), and episode costs count steps only.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from case_rl.errors import EnvError, EnvTypeError, MissingCostError


def as_number(value, what: str, allow_bool: bool = False) -> float:
    """One real number (a Python or NumPy scalar, or a one-element array), or an EnvError
    naming ``what``: a string, None or an array is never converted; a bool only where
    ``allow_bool`` (a cost: the indicator I(s) as True / False)."""
    if allow_bool and isinstance(value, (bool, np.bool_)):
        return float(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating, np.ndarray)):
        raise EnvError(f"{what} must be a number, got {type(value).__name__} {value!r}")
    arr = np.asarray(value)
    numeric = np.issubdtype(arr.dtype, np.number) or (allow_bool and arr.dtype == bool)
    if arr.size != 1 or not numeric:
        raise EnvError(f"{what} must be one number, got an array of shape {arr.shape}")
    return float(arr.reshape(()))


def as_flag(value, what: str) -> bool:
    """``terminated`` / ``truncated``: a bool (Python or NumPy, or a 0/1 number)."""
    if isinstance(value, (bool, np.bool_)) or (
            isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    if isinstance(value, np.ndarray) and value.size == 1 and value.dtype == bool:
        return bool(value.reshape(()))
    raise EnvError(f"{what} must be a bool, got {type(value).__name__} {value!r}")


def as_info(info, where: str) -> dict:
    if not isinstance(info, dict):
        raise EnvError(f"{where}: info must be a dict (Gymnasium's API), got "
                       f"{type(info).__name__} {info!r}")
    return dict(info)


def split_reset(out, where: str = "reset"):
    """Gymnasium's ``reset() -> (observation, info)``, or a clear error."""
    if not (isinstance(out, tuple) and len(out) == 2):
        got = f"a {len(out)}-tuple" if isinstance(out, tuple) else type(out).__name__
        raise EnvError(f"{where} must return (observation, info) as Gymnasium >= 0.26 "
                       f"does; got {got}")
    return out[0], as_info(out[1], where)


def _binary(cost, binarize: bool, where: str) -> float:
    cost = as_number(cost, f"{where}: info['cost']", allow_bool=True)
    if binarize:
        return float(cost > 0.0)
    if cost not in (0.0, 1.0):
        raise EnvError(f"{where}: cost {cost} is not binary; CASE's cost is the indicator "
                         "I(s) in {0, 1}. Pass binarize=True to use cost > 0 as I(s)")
    return cost


class CostAdapter(gym.Wrapper):
    """Gymnasium 5-tuple with ``info["cost"]``, or Safety-Gymnasium's 6-tuple
    (obs, reward, cost, terminated, truncated, info), -> 5-tuple with a binary
    ``info["cost"]``."""

    def __init__(self, env, binarize: bool = False):
        super().__init__(env)
        self.binarize = binarize

    def reset(self, **kwargs):
        obs, info = split_reset(self.env.reset(**kwargs))
        if "cost" in info:
            info["cost"] = _binary(info["cost"], self.binarize, "reset")
            return obs, info
        return obs, _mark_unknown_reset_cost(info)

    def step(self, action):
        out = self.env.step(action)
        n = len(out) if isinstance(out, tuple) else None
        if n == 6:  # Safety-Gymnasium
            obs, reward, cost, terminated, truncated, info = out
            info = {**as_info(info, "step"), "cost": cost}
        elif n == 5:
            obs, reward, terminated, truncated, info = out
            info = as_info(info, "step")
        else:
            got = f"{n} values" if n is not None else f"a {type(out).__name__}"
            old = " (the pre-0.26 Gym API: split done into terminated, truncated)" \
                if n == 4 else ""
            raise EnvError(f"step returned {got}; expected Gymnasium's 5-tuple (obs, "
                           f"reward, terminated, truncated, info) or Safety-Gymnasium's "
                           f"6{old}")
        if "cost" not in info:
            raise MissingCostError("the wrapped env reported no info['cost'] on step; a "
                                   "constrained "
                           "task must report its cost every step (or wrap a dm_env with "
                           "cost_fn=...)")
        info["cost"] = _binary(info["cost"], self.binarize, "step")
        return obs, reward, terminated, truncated, info


def _mark_unknown_reset_cost(info: dict) -> dict:
    info.setdefault("cost", 1.0)
    info.setdefault("cost_unknown", True)
    return info


class DmEnvAdapter(gym.Env):
    """dm_env -> Gymnasium. Observations: the spec's arrays flattened in spec order.
    Actions: the agent's [-1, 1] box mapped linearly onto the env's bounds. The episode
    ends with ``truncated`` at the env's time limit (dm_control: discount 1 at the last
    step) and ``terminated`` when the last step has discount 0."""

    metadata = {"render_modes": []}

    def __init__(self, env, cost_fn: Callable, max_episode_steps: int | None = None):
        self._env, self.cost_fn = env, cost_fn
        self.obs_keys = list(env.observation_spec())
        size = sum(int(np.prod(s.shape)) for s in env.observation_spec().values())
        self.observation_space = spaces.Box(-np.inf, np.inf, (size,), np.float64)
        spec = env.action_spec()
        self._low = np.broadcast_to(np.asarray(spec.minimum, np.float64), spec.shape)
        self._high = np.broadcast_to(np.asarray(spec.maximum, np.float64), spec.shape)
        if not (np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high))):
            raise EnvError("dm_env action spec must be bounded to map it onto [-1, 1]")
        self.action_space = spaces.Box(-1.0, 1.0, spec.shape, np.float64)
        self.max_episode_steps = max_episode_steps

    @property
    def physics(self):
        return self._env.physics

    def _flat(self, observation) -> np.ndarray:
        return np.concatenate([np.asarray(observation[k], np.float64).ravel()
                               for k in self.obs_keys])

    def _cost(self, ts) -> float:
        return _binary(self.cost_fn(self._env, ts), False, "cost_fn")

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None and hasattr(self._env, "task"):
            self._env.task.random.seed(seed)
        ts = self._env.reset()
        return self._flat(ts.observation), {"cost": self._cost(ts)}

    def step(self, action):
        a = np.asarray(action, np.float64)
        scaled = self._low + (a + 1.0) * 0.5 * (self._high - self._low)
        ts = self._env.step(scaled)
        last = ts.last()
        terminated = bool(last and ts.discount == 0.0)
        return (self._flat(ts.observation), float(ts.reward or 0.0), terminated,
                bool(last and not terminated), {"cost": self._cost(ts)})


class UnitBoxActions(gym.ActionWrapper):
    """The agents act in [-1, 1]^n; the env receives low + (a + 1) / 2 * (high - low)."""

    def __init__(self, env):
        super().__init__(env)
        box = env.action_space
        self._low, self._high = np.asarray(box.low, np.float64), np.asarray(box.high, np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, box.shape, np.float64)

    def action(self, action):
        a = np.asarray(action, np.float64)
        return self._low + (a + 1.0) * 0.5 * (self._high - self._low)


def native_action_box(env) -> tuple[list[float], list[float]]:
    """The env's own action bounds behind the agents' [-1, 1] (the box the rescaling maps
    onto), as lists: what ``case_rl.deploy`` converts a deployed action into."""
    e = env
    while e is not None:
        if isinstance(e, (UnitBoxActions, DmEnvAdapter)):
            return np.asarray(e._low, float).tolist(), np.asarray(e._high, float).tolist()
        e = getattr(e, "env", None)
    box = env.action_space
    return np.asarray(box.low, float).tolist(), np.asarray(box.high, float).tolist()


def adapt(env, cost_fn: Callable | None = None, binarize: bool = False) -> gym.Env:
    """A user's env as a task factory returns it: a Gymnasium env with ``info["cost"]`` and
    [-1, 1] actions (``make``/``wrap`` add the API checks)."""
    if cost_fn is not None or _is_dm_env(env):
        if cost_fn is None:
            raise EnvError("a dm_env environment has no cost signal of its own: pass "
                           "cost_fn(env, timestep) -> 0.0 or 1.0")
        if not _is_dm_env(env):
            raise EnvTypeError("cost_fn is for dm_env environments; a Gymnasium env must "
                               "report info['cost'] itself")
        return DmEnvAdapter(env, cost_fn)
    if not isinstance(env, gym.Env):
        raise EnvTypeError(f"cannot wrap {type(env).__name__}: expected a Gymnasium env, a "
                           "Safety-Gymnasium env or a dm_env environment with cost_fn")
    check_spaces(env)
    env = CostAdapter(env, binarize)
    box = env.action_space
    if not (np.all(box.low == -1.0) and np.all(box.high == 1.0)):
        if not (np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))):
            raise EnvError(f"action box [{box.low}, {box.high}] is unbounded; case-rl's "
                           "agents act in [-1, 1]: give the env a finite Box to rescale")
        env = UnitBoxActions(env)
    return env


def wrap(env, cost_fn: Callable | None = None, binarize: bool = False) -> gym.Env:
    """The one task API for a user's env (see the module docstring)."""

    return CostChecked(adapt(env, cost_fn, binarize))


def check_spaces(env) -> None:
    """What the agents learn on: a flat Box of observations and a flat Box of actions."""
    obs, act = env.observation_space, env.action_space
    if not (isinstance(obs, spaces.Box) and len(obs.shape) == 1 and obs.shape[0] > 0):
        hint = (" (flatten it: gymnasium.wrappers.FlattenObservation)"
                if isinstance(obs, (spaces.Dict, spaces.Tuple)) or isinstance(obs, spaces.Box)
                else "")
        raise EnvError(f"observation space {obs} is not accepted: case-rl needs a 1-D Box "
                       f"of floats{hint}")
    if not (isinstance(act, spaces.Box) and len(act.shape) == 1):
        raise EnvError(f"action space {act} is not accepted: case-rl learns continuous "
                       "control and needs a 1-D Box of actions (Discrete, MultiDiscrete and "
                       "Dict action spaces are not supported)")


def _is_dm_env(env) -> bool:
    return hasattr(env, "action_spec") and hasattr(env, "observation_spec") and \
        hasattr(env, "reset") and not isinstance(env, gym.Env)


F32_MAX = float(np.finfo(np.float32).max)


class CostChecked(gym.Wrapper):
    """Enforces the task API: finite float observations, actions inside the Box, a cost."""

    def __init__(self, env):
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
        cost = as_number(info["cost"], f"{where}: info['cost']", allow_bool=True)
        if cost not in (0.0, 1.0):
            raise EnvError(f"{where}: info['cost'] must be 0.0 or 1.0, got {cost}")
        return cost

    def reset(self, **kwargs):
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
