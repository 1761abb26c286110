"""Probe: each way a user's env can break the task API, through ``case_rl.envs.wrap``;
prints one line per case with what case-rl answers (a ``CaseRLError`` message, never a
traceback). ``python scripts/probe_env_api.py``; tests/test_inputs.py runs the same list."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from case_rl.envs import wrap
from case_rl.errors import CaseRLError


class Base(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        return np.zeros(2), {"cost": 0.0}

    def step(self, action):
        return np.zeros(2), 0.0, False, False, {"cost": 0.0}


def broken(name, reset=None, step=None, obs_space=None):
    attrs = {}
    if reset is not None:
        attrs["reset"] = lambda self, *, seed=None, options=None: reset()
    if step is not None:
        attrs["step"] = lambda self, action: step()
    if obs_space is not None:
        attrs["observation_space"] = obs_space
    return name, type(name.replace(" ", "_"), (Base,), attrs)


CASES = [
    broken("reset returns a bare observation", reset=lambda: np.zeros(2)),
    broken("reset returns a 3-tuple", reset=lambda: (np.zeros(2), {}, 0)),
    broken("string observation", reset=lambda: ("abc", {"cost": 0.0})),
    broken("observation of the wrong shape", reset=lambda: (np.zeros(3), {"cost": 0.0})),
    broken("info is not a dict", step=lambda: (np.zeros(2), 0.0, False, False, 0.0)),
    broken("string cost", step=lambda: (np.zeros(2), 0.0, False, False, {"cost": "0"})),
    broken("None cost", step=lambda: (np.zeros(2), 0.0, False, False, {"cost": None})),
    broken("non-binary cost", step=lambda: (np.zeros(2), 0.0, False, False, {"cost": 0.5})),
    broken("no cost", step=lambda: (np.zeros(2), 0.0, False, False, {})),
    broken("None reward", step=lambda: (np.zeros(2), None, False, False, {"cost": 0.0})),
    broken("string reward", step=lambda: (np.zeros(2), "1.5", False, False, {"cost": 0.0})),
    broken("array reward", step=lambda: (np.zeros(2), np.ones(2), False, False, {"cost": 0.0})),
    broken("NaN reward", step=lambda: (np.zeros(2), np.nan, False, False, {"cost": 0.0})),
    broken("array terminated", step=lambda: (np.zeros(2), 0.0, np.array([True, False]),
                                             False, {"cost": 0.0})),
    broken("string truncated", step=lambda: (np.zeros(2), 0.0, False, "no", {"cost": 0.0})),
    broken("old 4-tuple step", step=lambda: (np.zeros(2), 0.0, False, {"cost": 0.0})),
    broken("NaN observation", step=lambda: (np.full(2, np.nan), 0.0, False, False,
                                            {"cost": 0.0})),
    broken("0-dimensional observation space",
           obs_space=gym.spaces.Box(-1.0, 1.0, (), np.float64)),
    broken("empty observation space", obs_space=gym.spaces.Box(-1.0, 1.0, (0,), np.float64)),
]


def probe(env_class) -> str:
    """What case-rl says to one broken env: 'error: ...' or 'accepted'."""
    try:
        env = wrap(env_class())
        env.reset(seed=0)
        env.step(np.zeros(1))
    except CaseRLError as e:
        return f"error: {e}"
    return "accepted"


def main() -> None:
    for name, cls in CASES:
        print(f"{name:<34} {probe(cls)}")


if __name__ == "__main__":
    main()
