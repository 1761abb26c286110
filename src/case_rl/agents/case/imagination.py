"""Imagined rollouts of pi_theta through one ensemble member (``lax.scan`` over time).

Member i's rollout is used with critic i (section 3.1); vmapping ``imagine`` over the
stacked ensemble gives all B rollouts in one call.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from case_rl.agents.case.config import ActorConfig
from case_rl.config import ModelConfig
from case_rl.core.policy import policy_sample
from case_rl.models.dynamics import ModelStats, predict_member


class Trajectory(NamedTuple):
    states: jnp.ndarray  # [H + 1, N, obs]: s_0..s_H
    actions: jnp.ndarray  # [H, N, act]
    log_probs: jnp.ndarray  # [H, N]
    rewards: jnp.ndarray  # [H, N]  predicted reward mean
    costs: jnp.ndarray  # [H, N]  predicted P(I(s_{t+1}) = 1) of transition t
    terminations: jnp.ndarray  # [H, N]  predicted P(d = 1)
    state_costs: jnp.ndarray  # [H, N]  I(s_t) of s_0..s_{H-1}: the start's, then predicted


def imagine(policy, net_i, stats: ModelStats, start_states, key, horizon: int,
            actor_cfg: ActorConfig, model_cfg: ModelConfig, start_costs=None,
            cost_fn=None) -> Trajectory:
    """Roll pi_theta out for ``horizon`` steps through member ``net_i``; differentiable
    in the policy (reparameterised actions and next-state samples).

    ``start_costs`` is I(s_0) of the start states (0 when omitted: safe starts). The
    paper's cost is a function of the state, c(s_t) = I(s_t), and C(s_t) starts with I_t
    (appendix A), so the safety targets use ``state_costs``: I(s_0), then the model's
    predicted I(s_{t}) of the transition into s_t. ``cost_fn`` (``model.cost_source=
    known``) replaces the model's cost head by the task's I(s) of the imagined state."""

    def step(state, key):
        k_act, k_next = jax.random.split(key)
        action, logp = policy_sample(policy, state, k_act, actor_cfg, stats)
        pred = predict_member(net_i, stats, state, action, model_cfg)
        noise = jax.random.normal(k_next, state.shape)
        next_state = pred.next_mean + pred.next_std * noise
        cost = jax.nn.sigmoid(pred.cost_logit) if cost_fn is None else cost_fn(next_state)
        out = (state, action, logp, pred.reward_mean, cost, jax.nn.sigmoid(pred.term_logit))
        return next_state, out

    last, (states, actions, logps, rewards, costs, terms) = jax.lax.scan(
        step, start_states, jax.random.split(key, horizon))
    states = jnp.concatenate([states, last[None]], axis=0)
    if start_costs is None:
        start_costs = jnp.zeros(start_states.shape[:-1])
    state_costs = jnp.concatenate([start_costs[None], costs[:-1]], axis=0)
    return Trajectory(states, actions, logps, rewards, costs, terms, state_costs)


def imagine_ensemble(policy, net, stats, start_states, key, horizon, actor_cfg, model_cfg,
                     start_costs=None, cost_fn=None):
    """All members from the same start states: every Trajectory field gets axis B first."""
    members = jax.tree_util.tree_leaves(eqx.filter(net, eqx.is_array))[0].shape[0]
    keys = jax.random.split(key, members)
    return eqx.filter_vmap(
        lambda n, k: imagine(policy, n, stats, start_states, k, horizon, actor_cfg, model_cfg,
                             start_costs, cost_fn),
        in_axes=(eqx.if_array(0), 0))(net, keys)


def random_action_branches(net, stats, start_states, start_costs, key, max_steps: int,
                           fraction: float, model_cfg: ModelConfig, cost_fn=None):
    """Replace ``fraction`` of the start states by states reached from them with k ~ U{1..
    max_steps} uniformly random actions through the ensemble-mean model.

    The safety filter evaluates the critic at states its planned actions reach (eq. 5), not
    only where pi_theta goes; branching part of the critics' rollouts there keeps the
    critic's targets (still on-policy from the branch state) covering what it is asked.
    """
    n, obs_dim = start_states.shape
    k_act, k_len, k_pick = jax.random.split(key, 3)
    act_dim = stats.in_mean.shape[0] - obs_dim
    actions = jax.random.uniform(k_act, (max_steps, n, act_dim), minval=-1.0, maxval=1.0)

    def step(s, a):
        pred = eqx.filter_vmap(lambda m: predict_member(m, stats, s, a, model_cfg),
                               in_axes=(eqx.if_array(0),))(net)
        nxt = pred.next_mean.mean(0)
        cost = jax.nn.sigmoid(pred.cost_logit).mean(0) if cost_fn is None else cost_fn(nxt)
        return nxt, (nxt, cost)

    _, (reached, reached_cost) = jax.lax.scan(step, start_states, actions)
    steps = jax.random.randint(k_len, (n,), 0, max_steps)
    rows = jnp.arange(n)
    use = jax.random.uniform(k_pick, (n,)) < fraction
    states = jnp.where(use[:, None], reached[steps, rows], start_states)
    costs = jnp.where(use, reached_cost[steps, rows], start_costs)
    return jax.lax.stop_gradient(states), jax.lax.stop_gradient(costs)
