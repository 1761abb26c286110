"""Ensemble value critic V_phi and ensemble safety critic V_xi^safe (section 3.1).

Member i is regressed on TD(lambda) targets computed from imagined rollouts through
model member i, bootstrapped with member i's slow (Polyak) target copy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from case_rl.agents.case.config import CriticConfig
from case_rl.agents.case.imagination import Trajectory
from case_rl.core.returns import reward_discounts, safety_discounts, td_lambda_returns
from case_rl.models.dynamics import normalise_obs
from case_rl.models.networks import apply_ensemble, make_ensemble


def init_critic_ensemble(key, members: int, obs_dim: int, cfg: CriticConfig):
    return make_ensemble(key, members, obs_dim, 1, cfg.hidden_units, cfg.hidden_layers,
                         cfg.activation)


def critic_inputs(states, stats, cfg: CriticConfig):
    """States as the critics see them: standardised with the model's statistics when
    ``cfg.normalize_inputs``, raw otherwise."""
    return normalise_obs(stats, states) if cfg.normalize_inputs else states


def ensemble_values(ens, states, stats, cfg: CriticConfig):
    """Member i evaluates ``states[i]`` ([B, ..., obs] -> [B, ...])."""
    return apply_ensemble(ens, critic_inputs(states, stats, cfg))[..., 0]


def member_returns(traj: Trajectory, values, safety_values, cfg: CriticConfig):
    """Per-member TD(lambda) returns R^i and C^i, each [B, H, N].

    ``traj`` fields and the value arrays carry the ensemble axis first.
    """
    disc_r = reward_discounts(cfg.gamma, traj.terminations)
    td = jax.vmap(td_lambda_returns, in_axes=(0, 0, 0, None))
    returns = td(traj.rewards, values, disc_r, cfg.td_lambda)
    return returns, member_cost_returns(traj, safety_values, cfg)


def member_cost_returns(traj: Trajectory, safety_values, cfg: CriticConfig):
    """Per-member TD(lambda) cost returns C^i [B, H, N] (the safety half of
    :func:`member_returns`)."""
    disc_c = safety_discounts(cfg.safety_gamma, traj.terminations, cfg.safety_uses_termination)
    td = jax.vmap(td_lambda_returns, in_axes=(0, 0, 0, None))
    return td(traj.state_costs, safety_values, disc_c, cfg.safety_td_lambda)


def critic_targets(traj: Trajectory, value_target, safety_target, stats, cfg: CriticConfig):
    traj = jax.lax.stop_gradient(traj)
    v = ensemble_values(value_target, traj.states, stats, cfg)
    vs = ensemble_values(safety_target, traj.states, stats, cfg)
    returns, cost_returns = member_returns(traj, v, vs, cfg)
    return jax.lax.stop_gradient(returns), jax.lax.stop_gradient(cost_returns)


def critic_loss(critics, states, returns, cost_returns, stats, cfg: CriticConfig):
    """0.5 ||v_i(s_t') - R^i(s_t')||^2 summed over members, averaged over t' and batch,
    for both critics. ``states`` is [B, H + 1, N, obs]; the last state has no target."""
    value, safety = critics
    v = ensemble_values(value, states[:, :-1], stats, cfg)
    vs = ensemble_values(safety, states[:, :-1], stats, cfg)
    value_loss = 0.5 * jnp.mean(jnp.square(v - returns), axis=(1, 2)).sum()
    safety_loss = 0.5 * jnp.mean(jnp.square(vs - cost_returns), axis=(1, 2)).sum()
    return value_loss + safety_loss, (value_loss, safety_loss)


def realized_safety_targets(safety_target, realized, stats, cfg: CriticConfig,
                            members: int):
    """Member i's target at real states from what followed them in their episode:
    G_t + gamma_safe^(T-t) V_i^target(s_T) (``realized`` = (G_t, that discount, s_T),
    :meth:`ReplayBuffer.realized_cost_to_go`). [B, batch]."""
    ctg, disc, s_end = realized
    v_end = ensemble_values(safety_target, jnp.broadcast_to(s_end, (members,) + s_end.shape),
                            stats, cfg)
    return jax.lax.stop_gradient(ctg[None] + disc[None] * v_end)


def safety_anchor_loss(safety, starts, targets, stats, cfg: CriticConfig):
    """0.5 ||V_i^safe(s) - target_i(s)||^2 at the real start states, summed over members and
    averaged over the batch (critic.safety_anchor weighs it beside the imagined targets)."""
    members = targets.shape[0]
    vs = ensemble_values(safety, jnp.broadcast_to(starts, (members,) + starts.shape), stats,
                         cfg)
    return 0.5 * jnp.mean(jnp.square(vs - targets), axis=1).sum()
