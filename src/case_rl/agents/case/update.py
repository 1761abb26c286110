"""CASE's update after an episode (Algorithm 1's last line, section 3.1): one critic step
(imagined rollouts from real states, TD(lambda) targets, Polyak targets), one actor step on
eq. (3) with its SGD step on lambda, all of an episode's pairs fused in one ``lax.scan``, and
the check that names the part that diverged."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from case_rl.agents.case.actor import actor_loss, imagined_tail_cost, lagrange_update
from case_rl.agents.case.config import CASEConfig
from case_rl.agents.case.critics import (
    critic_loss,
    critic_targets,
    ensemble_values,
    realized_safety_targets,
    safety_anchor_loss,
)
from case_rl.agents.case.imagination import imagine_ensemble, random_action_branches
from case_rl.core.checks import SATURATED, all_finite
from case_rl.core.policy import policy_pre_tanh_mean
from case_rl.errors import TrainingDivergedError
from case_rl.models.networks import polyak_update
from case_rl.models.training import owed_chunks


class CASEParams(eqx.Module):
    policy: eqx.nn.MLP
    model: eqx.nn.MLP  # stacked ensemble
    value: eqx.nn.MLP  # stacked ensemble
    safety: eqx.nn.MLP  # stacked ensemble
    value_target: eqx.nn.MLP
    safety_target: eqx.nn.MLP
    stats: tuple  # ModelStats
    lagrange: jnp.ndarray


class OptStates(NamedTuple):
    model: optax.OptState
    critics: optax.OptState
    policy: optax.OptState


def _clipped_adam(lr: float, clip: float):
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


def critic_step(params: CASEParams, opt_state, starts, start_costs, key, cfg: CASEConfig,
                cost_fn=None, realized=None):
    """One critic update: imagine from real states, TD(lambda) targets, regress, Polyak.
    ``cost_fn``: the task's I(s) when ``model.cost_source=known``, else None (cost head).
    ``realized``: what followed the real starts (critics.realized_safety_targets), read
    when ``critic.safety_anchor`` > 0 (before the random-action branches move them)."""
    anchor = None
    if cfg.critic.safety_anchor > 0:
        anchor = (starts, realized_safety_targets(params.safety_target, realized, params.stats,
                                                  cfg.critic, cfg.model.ensemble_size))
    if cfg.critic.random_action_starts > 0:
        key, sub = jax.random.split(key)
        starts, start_costs = random_action_branches(
            params.model, params.stats, starts, start_costs, sub, cfg.filter.plan_steps,
            cfg.critic.random_action_starts, cfg.model, cost_fn)
    traj = imagine_ensemble(params.policy, params.model, params.stats, starts, key,
                            cfg.critic.horizon, cfg.actor, cfg.model, start_costs, cost_fn)
    returns, cost_returns = critic_targets(traj, params.value_target, params.safety_target,
                                           params.stats, cfg.critic)
    critics = (params.value, params.safety)
    states = jax.lax.stop_gradient(traj.states)

    def loss_fn(critics):
        loss, (v_loss, s_loss) = critic_loss(critics, states, returns, cost_returns,
                                             params.stats, cfg.critic)
        if anchor is not None:
            loss = loss + cfg.critic.safety_anchor * safety_anchor_loss(
                critics[1], *anchor, params.stats, cfg.critic)
        return loss, (v_loss, s_loss)

    (loss, (v_loss, s_loss)), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(
        critics)
    opt = _clipped_adam(cfg.critic.learning_rate, cfg.critic.grad_clip)
    updates, opt_state = opt.update(grads, opt_state, eqx.filter(critics, eqx.is_array))
    value, safety = eqx.apply_updates(critics, updates)
    params = eqx.tree_at(
        lambda p: (p.value, p.safety, p.value_target, p.safety_target), params,
        (value, safety, polyak_update(params.value_target, value, cfg.critic.polyak),
         polyak_update(params.safety_target, safety, cfg.critic.polyak)))
    return params, opt_state, {"value_loss": v_loss, "safety_loss": s_loss}


def actor_step(params: CASEParams, opt_state, safe_starts, key, cfg: CASEConfig,
               cost_limit: float, cost_fn=None, behaviour=None, constraint_starts=None,
               realized_constraint=None):
    """One policy update on eq. (3) and one SGD step on lambda. ``behaviour``: the policy
    that collected the last episode (read when actor.trust_region > 0).
    ``constraint_starts`` (``actor.constraint_window``; None = the paper): the states
    whose imagined tail cost C the lambda step reads, instead of ``safe_starts``'.
    ``realized_constraint`` (``actor.constraint_source=realized``; None = the paper): a
    scalar the lambda step reads instead of any imagined C.

    Why: lambda's dual step should measure the constraint of the policy it prices, on
    that policy's own states. From the whole buffer's safe states, old states near the
    limit that the current policy no longer visits keep C above the limit: on
    SafetyHopperVelocity-v1 (seed 0, after 8 726 steps, none of the last five episodes
    violating) C was 0.141 from all safe states and 0.008 from the last 2 000, and lambda
    had risen to 5.7 (docs/notes/defaults-across-tasks.md, section 51)."""
    others = (params.model, params.value, params.safety, params.stats)
    cfgs = (cfg.model, cfg.critic, cfg.actor, cost_fn)
    (loss, info), grads = eqx.filter_value_and_grad(actor_loss, has_aux=True)(
        params.policy, others, safe_starts, key, params.lagrange, cfgs, behaviour)
    opt = _clipped_adam(cfg.actor.learning_rate, cfg.actor.grad_clip)
    updates, opt_state = opt.update(grads, opt_state, eqx.filter(params.policy, eqx.is_array))
    policy = eqx.apply_updates(params.policy, updates)
    constraint = info["cost_return"]
    if constraint_starts is not None:  # same policy and key, the recent states
        constraint = jax.lax.stop_gradient(
            imagined_tail_cost(params.policy, others, constraint_starts, key, cfgs))
        info = {**info, "constraint_return": constraint}
    if realized_constraint is not None:
        constraint = realized_constraint
        info = {**info, "constraint_return": constraint}
    lagrange = lagrange_update(params.lagrange, constraint, cost_limit,
                               cfg.actor.lagrange_lr)
    params = eqx.tree_at(lambda p: (p.policy, p.lagrange), params, (policy, lagrange))
    return params, opt_state, info


def key_chain(key, n: int):
    """``n`` subkeys drawn one after another as ``key, sub = split(key)`` would, and the
    final key: an episode's update keys in one call, the same stream as drawing them one
    by one."""
    def draw(k, _):
        k, sub = jax.random.split(k)
        return k, sub

    return jax.lax.scan(draw, key, None, length=n)


def update_pairs(params: CASEParams, critic_opt, policy_opt, starts, start_costs,
                 safe_starts, keys, cfg: CASEConfig, cost_limit: float, cost_fn=None,
                 realized=None, behaviour=None, constraint_starts=None,
                 realized_constraint=None):
    """All of an episode's ``critic_step``/``actor_step`` pairs in one ``lax.scan``: one
    dispatch instead of two per pair, no host round trip between them. A pair is
    K = ``critic.steps_per_pair`` critic steps, then one actor step. ``starts`` and
    ``start_costs`` ([U, K, ...]), ``safe_starts`` ([U, ...]) and ``keys`` ([U, K + 1, ...]:
    the critic steps', then the actor's) carry the update index first, as does
    ``realized`` ([U, K, ...] each; None unless critic.safety_anchor > 0). ``behaviour``:
    the policy that collected the last episode (actor_step); ``constraint_starts``
    ([U, ...] or None) the lambda step's states and ``realized_constraint`` (a scalar or
    None) its realized C (actor_step). Returns the last pair's metrics, as the per-step
    loop did."""
    arrays, static = eqx.partition(params, eqx.is_array)
    k_critic = cfg.critic.steps_per_pair

    def critic_steps(p, critic_opt, s, s_cost, k, real):
        if k_critic == 1:  # no inner loop: the same program as before the option existed
            return critic_step(p, critic_opt, s[0], s_cost[0], k[0], cfg, cost_fn,
                               jax.tree_util.tree_map(lambda x: x[0], real))
        arrays, static = eqx.partition(p, eqx.is_array)

        def one(carry, xs):
            p, opt, info = critic_step(eqx.combine(carry[0], static), carry[1], *xs[:3], cfg,
                                       cost_fn, xs[3])
            return (eqx.filter(p, eqx.is_array), opt), info

        (arrays, critic_opt), infos = jax.lax.scan(one, (arrays, critic_opt),
                                                   (s, s_cost, k, real))
        return (eqx.combine(arrays, static), critic_opt,
                jax.tree_util.tree_map(lambda x: x[-1], infos))  # the last step's losses

    def pair(carry, xs):
        arrays, critic_opt, policy_opt = carry
        s, s_cost, safe_s, k, real, constraint_s = xs
        p = eqx.combine(arrays, static)
        p, critic_opt, c_info = critic_steps(p, critic_opt, s, s_cost, k[:k_critic], real)
        s = s[-1]  # the last critic step's batch, for the check below
        # finite parameters can still be absurd (1e30 weights): also check what the
        # updated networks output on this batch, so the part that broke is the one named
        members = jnp.broadcast_to(s, (cfg.model.ensemble_size,) + s.shape)
        safety_values = ensemble_values(p.safety, members, p.stats, cfg.critic)
        # a safety value is a discounted sum of costs in {0, 1}: far outside
        # [0, 1 / (1 - safety_gamma)] the critics have diverged, finite or not
        finite = {"critics": all_finite((
            p.value, p.safety, c_info, ensemble_values(p.value, members, p.stats, cfg.critic),
            safety_values)) & jnp.all(jnp.abs(safety_values) < SAFETY_VALUE_BOUND / (
                1.0 - cfg.critic.safety_gamma))}
        p, policy_opt, a_info = actor_step(p, policy_opt, safe_s, k[k_critic], cfg,
                                           cost_limit, cost_fn, behaviour, constraint_s,
                                           realized_constraint)
        # divergence checks, one reduction each, inside the same call (no host round trip)
        # a saturated tanh (|mu| >= SATURATED) has no gradient left: diverged too
        finite["actor"] = all_finite((p.policy, a_info)) & jnp.all(jnp.abs(
            policy_pre_tanh_mean(p.policy, safe_s, cfg.actor, p.stats)) < SATURATED)
        finite["lambda"] = all_finite(p.lagrange)
        return (eqx.filter(p, eqx.is_array), critic_opt, policy_opt), (
            {**c_info, **a_info}, finite)

    (arrays, critic_opt, policy_opt), (infos, finite) = jax.lax.scan(
        pair, (arrays, critic_opt, policy_opt),
        (starts, start_costs, safe_starts, keys, realized, constraint_starts))
    last = jax.tree_util.tree_map(lambda x: x[-1], infos)
    # index of the first pair whose part went non-finite (the number of pairs if none):
    # once one part diverges the others follow, so the first one is the one to name
    n = starts.shape[0]
    for part in DIVERGENCE_PARTS:
        last[f"nonfinite_{part}"] = jnp.where(jnp.all(finite[part]), n,
                                              jnp.argmin(finite[part]))
    return eqx.combine(arrays, static), critic_opt, policy_opt, last


DIVERGENCE_PARTS = ("critics", "actor", "lambda")  # their order within one pair
SAFETY_VALUE_BOUND = 100.0  # x 1 / (1 - safety_gamma), the largest true safety value


def check_finite(info: dict, lagrange: float, n_pairs: int, cfg: CASEConfig,
                 data_hint=lambda: "") -> None:
    """Raise :class:`TrainingDivergedError` naming the part (critics, actor, lambda) that
    went non-finite first in the update pairs, or a lambda above ``actor.max_lagrange``.
    ``data_hint()``: a sentence on the data's scale, asked for only on an error."""
    hints = {"critics": f"critic.learning_rate (now {cfg.critic.learning_rate})",
             "actor": f"actor.learning_rate (now {cfg.actor.learning_rate})",
             "lambda": f"actor.lagrange_lr (now {cfg.actor.lagrange_lr})"}
    bad = [(int(info[f"nonfinite_{p}"]), i, p) for i, p in enumerate(DIVERGENCE_PARTS)
           if int(info[f"nonfinite_{p}"]) < n_pairs]
    if bad:
        pair, _, part = min(bad)
        what = "non-finite loss or parameters" + {
            "actor": " or a saturated policy (|pre-tanh mean| >= 1e6)",
            "critics": " or safety values far outside [0, 1 / (1 - critic.safety_gamma)]"
        }.get(part, "")
        raise TrainingDivergedError(
            f"{part}: {what} in update pair {pair + 1} of {n_pairs}; lower {hints[part]}"
            f"{data_hint()}")
    if lagrange > cfg.actor.max_lagrange:
        raise TrainingDivergedError(
            f"lambda: Lagrange multiplier {lagrange:.4g} exceeds actor.max_lagrange "
            f"({cfg.actor.max_lagrange:g}); lower {hints['lambda']} or check actor.cost_limit"
            f"{data_hint()}")


UPDATE_CHUNK = 25  # pairs per jitted call when train.updates_per_step is set


def update_chunks(train, added: int, new: int) -> list[int]:
    """The update pairs after an episode, as the lengths of the jitted calls that run them:
    ``[updates_per_episode]``; or, with ``updates_per_step`` r, the whole chunks of
    UPDATE_CHUNK pairs that r x (env steps so far) completed during the ``new`` steps of
    this episode. One compiled shape for every episode length, and the rate is exact over
    a run: an episode shorter than a chunk's worth leaves its pairs to a later one.
    ``added``: transitions ever added to the buffer, this episode's included."""
    if train.updates_per_step is None:
        return [train.updates_per_episode]
    return owed_chunks(train.updates_per_step, added, new, UPDATE_CHUNK)
