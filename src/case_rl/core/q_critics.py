"""Q(s, a) critics of the model-free baselines: a stack of MLPs on [s, a], vmapped.

Two members are the clipped double-Q pair (Fujimoto et al. 2018), one the cost critic.
"""

from __future__ import annotations

import jax.numpy as jnp

from case_rl.models.networks import apply_ensemble, make_ensemble


def init_q(key, members: int, obs_dim: int, act_dim: int, width: int, depth: int,
           activation: str):
    return make_ensemble(key, members, obs_dim + act_dim, 1, width, depth, activation)


def q_values(q, obs, act) -> jnp.ndarray:
    """[members, batch]: every member on the same (s, a) batch."""
    x = jnp.concatenate([obs, act], -1)
    members = q.layers[0].weight.shape[0]
    return apply_ensemble(q, jnp.broadcast_to(x, (members,) + x.shape))[..., 0]


def clipped_double_q(q_target, obs, act) -> jnp.ndarray:
    """min over the pair: the target that curbs Q-learning's overestimation."""
    return q_values(q_target, obs, act).min(0)


def bellman_target(reward, terminated, gamma: float, next_value) -> jnp.ndarray:
    """y = r + gamma * (1 - d) * V(s'): no bootstrap from a terminal state."""
    return reward + gamma * (1.0 - terminated) * next_value


def cost_critic_target(params, batch, cfg, mean_action) -> jnp.ndarray:
    """The Lagrangian baselines' cost critic target, SAC and TD3 alike: c + gamma (1 - d)
    Q_c'(s', mu(s')), the target cost critic at the policy's mean next action (OmniSafe's
    ``_update_cost_critic``). ``mean_action(actor, obs, cfg)`` is the algorithm's own."""
    next_a = mean_action(params.actor, batch["next_obs"], cfg)
    next_c = q_values(params.qc_target, batch["next_obs"], next_a)[0]
    return bellman_target(batch["cost"], batch["terminated"], cfg.critic.gamma, next_c)


def q_regression_loss(q, obs, act, target) -> jnp.ndarray:
    """Sum over members of the mean squared error to one shared target (OmniSafe's
    ``mse(q1, y) + mse(q2, y)``)."""
    return ((q_values(q, obs, act) - target[None]) ** 2).mean(-1).sum()
