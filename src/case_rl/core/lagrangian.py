"""Lagrange multipliers of the model-free baselines (OmniSafe 0.5's ``Lagrange`` and
``PIDLagrangian``), as pure functions on array state so that they run inside a jitted update
and checkpoint with the parameters.

- Gradient Lagrangian: lambda minimises ``-lambda * (J_c - d)`` with Adam, then is projected
  onto [0, upper]: it grows while the mean episode cost J_c exceeds the limit d.
- PID Lagrangian (Stooke, Achiam, Abbeel 2020): lambda = max(0, Kp * EMA(e) + I + Kd * D)
  with e = J_c - d, I = max(0, I + Ki * e), D = max(0, EMA(J_c) - EMA(J_c) ``delay`` updates
  ago); with ``sum_norm`` the actor loss is divided by (1 + lambda) and lambda is not capped
  (OmniSafe caps at ``penalty_max`` only without sum or diff normalisation).

CASE's own multiplier is eq. (3)'s plain SGD step (``agents/case/actor.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import optax


class LagrangeState(NamedTuple):
    multiplier: jnp.ndarray  # lambda, scalar
    opt_state: optax.OptState  # Adam's moments


def lagrange_init(init: float, lr: float) -> LagrangeState:
    lam = jnp.asarray(init, jnp.float32)
    return LagrangeState(lam, optax.adam(lr).init(lam))


def lagrange_step(state: LagrangeState, mean_ep_cost, cost_limit: float, lr: float,
                  upper: float | None = None) -> LagrangeState:
    """One Adam step on ``-lambda * (J_c - d)`` (its gradient is ``-(J_c - d)``), then
    lambda clamped to [0, upper]."""
    grad = -(jnp.asarray(mean_ep_cost, jnp.float32) - cost_limit)
    updates, opt_state = optax.adam(lr).update(grad, state.opt_state, state.multiplier)
    lam = jnp.clip(optax.apply_updates(state.multiplier, updates), 0.0, upper)
    return LagrangeState(lam, opt_state)


class PIDState(NamedTuple):
    integral: jnp.ndarray  # I (starts at the initial multiplier, as OmniSafe's does)
    delta_p: jnp.ndarray  # EMA of the error e
    cost_d: jnp.ndarray  # EMA of J_c
    history: jnp.ndarray  # [delay] past cost_d, newest last (a deque of maxlen delay)
    count: jnp.ndarray  # how many entries of ``history`` are filled (from the end)
    multiplier: jnp.ndarray  # lambda


def pid_init(init: float, delay: int) -> PIDState:
    z = jnp.zeros((), jnp.float32)
    # the deque starts as [0.0]: one filled entry
    # lambda itself is 0 until the first update (OmniSafe's _cost_penalty); ``init`` seeds I
    return PIDState(jnp.asarray(init, jnp.float32), z, z, jnp.zeros((delay,), jnp.float32),
                    jnp.asarray(1, jnp.int32), z)


class PIDGains(NamedTuple):
    """The PID update's constants; their defaults are ``PIDConfig``'s (OmniSafe's)."""

    kp: float
    ki: float
    kd: float
    ema_p: float  # EMA coefficient of the proportional term
    ema_d: float  # EMA coefficient of the cost the derivative is taken of
    sum_norm: bool
    diff_norm: bool
    penalty_max: float


def pid_step(state: PIDState, mean_ep_cost, cost_limit: float, g: PIDGains) -> PIDState:
    """One PID update on the episode cost (OmniSafe's ``pid_update``, step for step)."""
    cost = jnp.asarray(mean_ep_cost, jnp.float32)
    delta = cost - cost_limit
    integral = jnp.maximum(0.0, state.integral + delta * g.ki)
    if g.diff_norm:
        integral = jnp.clip(integral, 0.0, 1.0)
    delta_p = g.ema_p * state.delta_p + (1 - g.ema_p) * delta
    cost_d = g.ema_d * state.cost_d + (1 - g.ema_d) * cost
    delay = state.history.shape[0]
    oldest = state.history[delay - state.count]
    pid_d = jnp.maximum(0.0, cost_d - oldest)
    lam = jnp.maximum(0.0, g.kp * delta_p + integral + g.kd * pid_d)
    if g.diff_norm:
        lam = jnp.minimum(1.0, lam)
    if not (g.diff_norm or g.sum_norm):
        lam = jnp.minimum(lam, g.penalty_max)
    history = jnp.roll(state.history, -1).at[-1].set(cost_d)
    count = jnp.minimum(state.count + 1, delay)
    return PIDState(integral, delta_p, cost_d, history, count, lam)
