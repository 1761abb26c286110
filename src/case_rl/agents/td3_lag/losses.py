"""TD3-Lagrangian's losses (Fujimoto et al. 2018 with OmniSafe's Lagrangian actor loss).

- reward critics: y = r + gamma (1 - d) min_j Q'_j(s', a'),
  a' = clip(mu'(s') + clip(N(0, sigma), -c, c), -1, 1)   (target policy smoothing)
- cost critic: y_c = c + gamma (1 - d) Q'_c(s', mu(s'))
- actor (every ``policy_delay`` critic updates):
  E[-Q_1(s, mu(s)) + lambda Q_c(s, mu(s))] / (1 + lambda)
- exploration: clip(mu(s) + N(0, sigma_explore), -1, 1)
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from case_rl.core.q_critics import (
    bellman_target,
    clipped_double_q,
    cost_critic_target,
    q_values,
)
from case_rl.models.networks import apply_mlp, make_mlp


def init_actor(key, obs_dim: int, act_dim: int, cfg):
    a = cfg.actor
    return make_mlp(key, obs_dim, act_dim, a.hidden_units, a.hidden_layers, a.activation)


def mean_action(actor, obs, cfg):
    return jnp.tanh(apply_mlp(actor, obs))


def explore_action(actor, obs, key, cfg):
    noise = cfg.actor.exploration_noise * jax.random.normal(key, (obs.shape[:-1]) + (
        actor.layers[-1].weight.shape[0],))
    return jnp.clip(mean_action(actor, obs, cfg) + noise, -1.0, 1.0)


def smoothed_target_action(actor_target, next_obs, key, cfg):
    a = mean_action(actor_target, next_obs, cfg)
    noise = jnp.clip(cfg.actor.target_noise * jax.random.normal(key, a.shape),
                     -cfg.actor.target_noise_clip, cfg.actor.target_noise_clip)
    return jnp.clip(a + noise, -1.0, 1.0)


def reward_target(params, batch, key, cfg):
    next_a = smoothed_target_action(params.actor_target, batch["next_obs"], key, cfg)
    next_v = clipped_double_q(params.q_target, batch["next_obs"], next_a)
    return bellman_target(batch["reward"], batch["terminated"], cfg.critic.gamma, next_v)


cost_target = partial(cost_critic_target, mean_action=mean_action)


def actor_loss(actor, params, obs, lam, key, cfg):
    a = mean_action(actor, obs, cfg)
    q_r = q_values(params.q, obs, a)[0]  # TD3's actor follows the first critic
    q_c = q_values(params.qc, obs, a)[0]
    lam = jax.lax.stop_gradient(lam)
    return jnp.mean(-q_r + lam * q_c) / (1.0 + lam)
