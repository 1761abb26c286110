"""SAC-Lagrangian's losses (Haarnoja et al. 2018 with OmniSafe's Lagrangian actor loss).

- reward critics: y = r + gamma (1 - d) (min_j Q'_j(s', a') - alpha log pi(a'|s')), a' ~ pi(s')
- cost critic: y_c = c + gamma (1 - d) Q'_c(s', mu(s')), mu the policy's mean action
- actor: E[alpha log pi(a|s) - min_j Q_j(s, a) + lambda Q_c(s, a)] / (1 + lambda), a ~ pi(s)
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.core.policy import init_policy, policy_mean_action, policy_sample
from case_rl.core.q_critics import (
    bellman_target,
    clipped_double_q,
    cost_critic_target,
    q_values,
)
from case_rl.models.dynamics import identity_stats


def _stats(obs_dim: int):
    return identity_stats(obs_dim, 1)  # policy.py standardises only with normalize_inputs


def init_actor(key, obs_dim: int, act_dim: int, cfg):
    """The squashed Gaussian with its log-std starting at 0 (std 1), as OmniSafe's actor
    starts (its raw log-std output, near 0, is clamped, not squashed): the smooth squash
    of core/policy.py maps a raw 0 to the middle of [min, max], -9 for SAC's [-20, 2], i.e.
    an almost deterministic start. The log-std half of the last bias offsets that."""
    actor = init_policy(key, obs_dim, act_dim, cfg.actor)
    lo, hi = cfg.actor.min_log_std, cfg.actor.max_log_std
    raw0 = float(np.arctanh(np.clip(2.0 * (0.0 - lo) / (hi - lo) - 1.0, -0.999, 0.999)))
    bias = actor.layers[-1].bias.at[act_dim:].set(raw0)
    return eqx.tree_at(lambda m: m.layers[-1].bias, actor, bias)


def explore_action(actor, obs, key, cfg):
    """a ~ pi(s): SAC explores with its own stochastic policy."""
    return policy_sample(actor, obs, key, cfg.actor, _stats(obs.shape[-1]))[0]


def mean_action(actor, obs, cfg):
    return policy_mean_action(actor, obs, cfg.actor, _stats(obs.shape[-1]))


def reward_target(params, batch, key, cfg):
    next_a, next_logp = policy_sample(params.actor, batch["next_obs"], key, cfg.actor,
                                      _stats(batch["obs"].shape[-1]))
    soft_v = clipped_double_q(params.q_target, batch["next_obs"], next_a) - \
        cfg.actor.alpha * next_logp
    return bellman_target(batch["reward"], batch["terminated"], cfg.critic.gamma, soft_v)


cost_target = partial(cost_critic_target, mean_action=mean_action)


def actor_loss(actor, params, obs, lam, key, cfg):
    a, logp = policy_sample(actor, obs, key, cfg.actor, _stats(obs.shape[-1]))
    q_r = q_values(params.q, obs, a).min(0)
    q_c = q_values(params.qc, obs, a)[0]
    lam = jax.lax.stop_gradient(lam)
    return jnp.mean(cfg.actor.alpha * logp - q_r + lam * q_c) / (1.0 + lam)
