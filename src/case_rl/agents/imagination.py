"""Imagined rollouts of pi_theta through one ensemble member (``lax.scan`` over time).

Member i's rollout is used with critic i (section 3.1); vmapping ``imagine`` over the
stacked ensemble gives all B rollouts in one call.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from case_rl.agents.policy import policy_sample
from case_rl.config import ActorConfig, ModelConfig
from case_rl.models.dynamics import ModelStats, predict_member


class Trajectory(NamedTuple):
    states: jnp.ndarray  # [H + 1, N, obs]: s_0..s_H
    actions: jnp.ndarray  # [H, N, act]
    log_probs: jnp.ndarray  # [H, N]
    rewards: jnp.ndarray  # [H, N]  predicted reward mean
    costs: jnp.ndarray  # [H, N]  predicted P(I = 1)
    terminations: jnp.ndarray  # [H, N]  predicted P(d = 1)


def imagine(policy, net_i, stats: ModelStats, start_states, key, horizon: int,
            actor_cfg: ActorConfig, model_cfg: ModelConfig) -> Trajectory:
    """Roll pi_theta out for ``horizon`` steps through member ``net_i``; differentiable
    in the policy (reparameterised actions and next-state samples)."""

    def step(state, key):
        k_act, k_next = jax.random.split(key)
        action, logp = policy_sample(policy, state, k_act, actor_cfg, stats)
        pred = predict_member(net_i, stats, state, action, model_cfg)
        noise = jax.random.normal(k_next, state.shape)
        next_state = pred.next_mean + pred.next_std * noise
        out = (state, action, logp, pred.reward_mean, jax.nn.sigmoid(pred.cost_logit),
               jax.nn.sigmoid(pred.term_logit))
        return next_state, out

    last, (states, actions, logps, rewards, costs, terms) = jax.lax.scan(
        step, start_states, jax.random.split(key, horizon))
    states = jnp.concatenate([states, last[None]], axis=0)
    return Trajectory(states, actions, logps, rewards, costs, terms)


def imagine_ensemble(policy, net, stats, start_states, key, horizon, actor_cfg, model_cfg):
    """All members from the same start states: every Trajectory field gets axis B first."""
    members = jax.tree_util.tree_leaves(eqx.filter(net, eqx.is_array))[0].shape[0]
    keys = jax.random.split(key, members)
    return eqx.filter_vmap(
        lambda n, k: imagine(policy, n, stats, start_states, k, horizon, actor_cfg, model_cfg),
        in_axes=(eqx.if_array(0), 0))(net, keys)
