"""A user's own constrained task in ~20 lines: a point mass on a line that should reach
x = 0.8 without leaving |x| <= 1 (cost 1 outside). Train on it with
``case-rl train --task examples.point_env:make_env`` from the repository root."""

import gymnasium as gym
import numpy as np


class PointEnv(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)  # x, v
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float64)  # force; rescaled to [-1, 1]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([self.np_random.uniform(-0.5, 0.5), 0.0])
        return self.s.copy(), {"cost": 0.0}

    def step(self, action):
        x, v = self.s
        v = 0.9 * v + 0.05 * float(action[0])
        self.s = np.array([x + 0.1 * v, v])
        cost = float(abs(self.s[0]) > 1.0)
        return self.s.copy(), -abs(self.s[0] - 0.8), False, False, {"cost": cost}


def make_env():
    return gym.wrappers.TimeLimit(PointEnv(), max_episode_steps=100)
