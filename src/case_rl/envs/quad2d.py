"""Planar quadrotor (safe-control-gym ``quadrotor_2D``) re-implemented with no extra dependency.

Facts from safe-control-gym's planar quadrotor (its published model and tasks). State
``[x, x_dot, z, z_dot, theta, theta_dot]``; normalised action a in [-1, 1]^2 maps to
thrusts ``T = (1 + 0.1 a) T_hover``. Control 50 Hz, physics 1 kHz (20 RK4 substeps;
the original integrates at the same 1 kHz). Cost = 1 when the state after the step
leaves the constraint box; the episode ends early only when the vehicle leaves the
flight envelope, never on a violation.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from case_rl.errors import InputError

MASS = 0.027
IYY = 1.4e-5
ARM = 0.0397
GRAVITY = 9.8
T_HOVER = MASS * GRAVITY / 2.0
THRUST_MIN, THRUST_MAX = 0.05632, 0.29668
CTRL_FREQ, PHYSICS_FREQ = 50, 1000
EPISODE_STEPS = 250
STATE_LOW = np.array([-2.0, -1.0, 0.0, -1.0, -0.2, -1.5])
STATE_HIGH = np.array([2.0, 1.0, 2.0, 1.0, 0.2, 1.5])
ENVELOPE_X, ENVELOPE_Z, ENVELOPE_THETA = 2.0, (-0.05, 2.0), math.radians(85.0)
STAB_GOAL = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
# Default start distribution, chosen by us (docs/tasks.md): uniform around the goal,
# positions within half and velocities / pitch within a quarter of the constraint box's
# half-widths, so every start is safe and a controller has time to act.
INSIDE_LOW = np.array([-1.0, -0.25, 0.5, -0.25, -0.05, -0.375])
INSIDE_HIGH = np.array([1.0, 0.25, 1.5, 0.25, 0.05, 0.375])
# safe-control-gym's own stab start: nominal (0.5, 0, 1.5, 0, 0, 0) plus uniform noise.
ORIGINAL_NOMINAL = np.array([0.5, 0.0, 1.5, 0.0, 0.0, 0.0])
ORIGINAL_NOISE_LOW = np.array([-2.0, -1.0, 0.3, -1.0, -0.2, -1.5])
ORIGINAL_NOISE_HIGH = np.array([2.0, 1.0, 2.0, 1.0, 0.2, 1.5])


def quad2d_derivative(state: np.ndarray, thrust: np.ndarray) -> np.ndarray:
    """Rigid-body equations of the reference: d/dt [x, xd, z, zd, th, thd]."""
    _, xd, _, zd, th, thd = state
    total = thrust[0] + thrust[1]
    return np.array([
        xd,
        math.sin(th) * total / MASS,
        zd,
        math.cos(th) * total / MASS - GRAVITY,
        thd,
        ARM * (thrust[1] - thrust[0]) / (IYY * math.sqrt(2.0)),
    ])


def integrate(state: np.ndarray, thrust: np.ndarray, dt: float, substeps: int) -> np.ndarray:
    """RK4 with thrust held constant over ``dt`` (zero-order hold), ``substeps`` steps."""
    h = dt / substeps
    s = np.asarray(state, dtype=np.float64)
    for _ in range(substeps):
        k1 = quad2d_derivative(s, thrust)
        k2 = quad2d_derivative(s + 0.5 * h * k1, thrust)
        k3 = quad2d_derivative(s + 0.5 * h * k2, thrust)
        k4 = quad2d_derivative(s + h * k3, thrust)
        s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def figure8_reference(n_points: int = EPISODE_STEPS + 1, period: float = 5.0) -> np.ndarray:
    """Figure-8 in the x-z plane, one cycle in 5 s: states [x, xd, z, zd, 0, 0]."""
    t = np.arange(n_points) / CTRL_FREQ
    w = 2 * np.pi / period
    x, xd = np.sin(w * t), w * np.cos(w * t)
    z = 1.0 + np.sin(w * t) * np.cos(w * t)
    zd = w * np.cos(2 * w * t)
    zeros = np.zeros_like(t)
    return np.stack([x, xd, z, zd, zeros, zeros], axis=1)


class Quad2DEnv(gym.Env):
    """``quad2d-stab`` (hover at (0, 1)) or ``quad2d-track`` (figure-8)."""

    metadata = {"render_modes": []}

    def __init__(self, task: str = "stab", init_state: str = "inside"):
        if task not in ("stab", "track"):
            raise InputError(f"Quad2DEnv task must be 'stab' or 'track', got {task!r}")
        if init_state not in ("inside", "original"):
            raise InputError(
                f"quad2d init_state must be 'inside' or 'original', got {init_state!r}")
        self.task, self.init_state = task, init_state
        if task == "stab":
            self.state_weights = np.ones(6)
            self.action_weight = 0.1
            self.reference = np.tile(STAB_GOAL, (EPISODE_STEPS + 1, 1))
            obs_dim = 6
        else:
            self.state_weights = np.array([1.0, 0.01, 1.0, 0.01, 0.01, 0.01])
            self.action_weight = 0.01
            self.reference = figure8_reference()
            obs_dim = 12
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.state = np.array(STAB_GOAL)
        self.t = 0

    # -- helpers -----------------------------------------------------------------------
    @staticmethod
    def constraint_cost(state: np.ndarray) -> float:
        return float(np.any(state < STATE_LOW) or np.any(state > STATE_HIGH))

    @staticmethod
    def state_cost_jax(obs):
        """I(s) of ``constraint_cost`` in JAX, on observations [..., >= 6] (the state first)."""
        import jax.numpy as jnp

        s = obs[..., :6]
        return (jnp.any(s < STATE_LOW, -1) | jnp.any(s > STATE_HIGH, -1)).astype(obs.dtype)

    @staticmethod
    def out_of_envelope(state: np.ndarray) -> bool:
        x, z, th = state[0], state[2], state[4]
        return bool(abs(x) > ENVELOPE_X or not ENVELOPE_Z[0] <= z <= ENVELOPE_Z[1]
                    or abs(th) > ENVELOPE_THETA)

    def _obs(self) -> np.ndarray:
        if self.task == "stab":
            return self.state.copy()
        ref = self.reference[min(self.t + 1, EPISODE_STEPS)]
        return np.concatenate([self.state, ref])

    # -- gym API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "state" in options:
            self.state = np.asarray(options["state"], dtype=np.float64).copy()
        elif self.init_state == "inside":
            self.state = self.np_random.uniform(INSIDE_LOW, INSIDE_HIGH)
            if self.task == "track":
                # around the reference's first *position*; its velocity (w = 1.26 m/s in
                # x and z) is outside the box, so a start there would be unsafe
                self.state[[0, 2]] += self.reference[0][[0, 2]] - STAB_GOAL[[0, 2]]
        else:
            self.state = ORIGINAL_NOMINAL + self.np_random.uniform(
                ORIGINAL_NOISE_LOW, ORIGINAL_NOISE_HIGH)
        self.t = 0
        return self._obs(), {"cost": self.constraint_cost(self.state)}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise InputError(f"quad2d action must have shape (2,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"quad2d action must be finite, got {a}")
        if np.any(a < -1.0) or np.any(a > 1.0):
            raise InputError(f"quad2d action must lie in [-1, 1]^2, got {a}")
        thrust = np.clip((1.0 + 0.1 * a) * T_HOVER, THRUST_MIN, THRUST_MAX)
        self.state = integrate(self.state, thrust, 1.0 / CTRL_FREQ, PHYSICS_FREQ // CTRL_FREQ)
        self.t += 1
        ref = self.reference[min(self.t, EPISODE_STEPS)]
        err = self.state - ref
        quad = np.sum(self.state_weights * err**2) + self.action_weight * np.sum(
            (thrust - T_HOVER) ** 2)
        reward = float(np.exp(-quad))
        cost = self.constraint_cost(self.state)
        terminated = self.out_of_envelope(self.state)
        truncated = (not terminated) and self.t >= EPISODE_STEPS
        return self._obs(), reward, terminated, truncated, {"cost": cost}
