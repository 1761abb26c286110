"""Pessimistic planning-based safety filter (section 3.2): trigger eq. (4), plan eq. (5).

The filter is written over three pure functions so that it can be checked on a
hand-built system as well as run on the learned one:

- ``dynamics(model_i, s, a) -> s'``  one ensemble member's mean prediction,
- ``safety_value(critic_i, s) -> v``  safety-critic member i,
- ``policy(s) -> a``  the base policy pi_theta (its mean action),

with ``models`` and ``critics`` stacked pytrees (ensemble axis first). Member i's
rollout is evaluated by critic i. Rollouts are deterministic (mean predictions, mean
policy action) so that eq. (5) is a smooth function of the planned actions.

Not in the paper, off by default: with ``FilterConfig.terminal_value`` set, a fourth
function ``dynamics_with_termination(model_i, s, a) -> (s', P(d = 1))`` (one forward pass
for both) makes a predicted termination an absorbing state of that safety value (see
:func:`count_termination`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from case_rl.agents.case.config import FilterConfig
from case_rl.core.checks import fail_closed


class FilterFns(NamedTuple):
    dynamics: Callable
    safety_value: Callable
    policy: Callable
    dynamics_with_termination: Callable | None = None  # read only when terminal_value is set


class FilterResult(NamedTuple):
    action: jnp.ndarray  # applied action: u_t when triggered, else a_t
    triggered: jnp.ndarray  # bool, s_t in S_recovery (eq. 4)
    worst_value: jnp.ndarray  # max over t' of the aggregated safety value (trigger rollout)
    base_objective: jnp.ndarray  # eq. (5) of the policy's own rollout
    plan_objective: jnp.ndarray  # eq. (5) of the applied plan (= base when not triggered)
    certified: jnp.ndarray  # bool: the values behind this decision are finite (fail_closed)


def count_termination(values, term_probs, terminal_value: float):
    """Safety values ``[H + 1]`` with predicted termination as an absorbing state worth
    ``terminal_value``: alive_k V(s_k) + (1 - alive_k) terminal_value, where alive_k =
    prod_{j<k} (1 - P(d_j = 1)) is the chance of reaching s_k without terminating.

    Why: the safety critic ignores termination (section 3.1), so eq. (5) alone rates a
    state the episode ends in (a fallen hopper, whose velocity cost is 0) as safe, and the
    filter can plan the robot into it. 1 / (1 - safety_gamma) counts a termination as a
    violation on every step from then on."""
    alive = jnp.concatenate([jnp.ones((1,), values.dtype), jnp.cumprod(1.0 - term_probs)])
    return alive * values + (1.0 - alive) * terminal_value


def rollout_safety_values(plan, horizon: int, state, models, critics, fns: FilterFns,
                          terminal_value: float | None = None):
    """Safety values ``[B, horizon + 1]`` of s_t..s_{t+H} for every member, and the
    actions used ``[B, horizon, act]``.

    The first ``len(plan)`` steps apply the planned actions u_t..u_{t+m}; the remaining
    steps apply the base policy pi_theta (eq. 5). A one-action plan [a_t] is the trigger's
    policy rollout from the sampled a_t (eq. 4). The split is static, so the policy is
    evaluated only where it acts. ``terminal_value`` None is the paper; a number applies
    :func:`count_termination` with ``fns.dynamics_with_termination``.
    """
    n_planned = plan.shape[0]
    if not 1 <= n_planned <= horizon:
        raise ValueError(f"plan length {n_planned} must lie in [1, horizon={horizon}]")
    if isinstance(terminal_value, str):
        raise ValueError(f"terminal_value {terminal_value!r} is derived from the task: resolve "
                         "the config with CASEConfig.for_task(spec) first (CASEAgent does)")
    counts = terminal_value is not None
    if counts and fns.dynamics_with_termination is None:
        raise ValueError("terminal_value is set but FilterFns.dynamics_with_termination is "
                         "None: the filter needs the model's termination probability")

    def one_member(model_i, critic_i):
        def transition(s, a):
            if counts:
                s_next, p_done = fns.dynamics_with_termination(model_i, s, a)
            else:
                s_next, p_done = fns.dynamics(model_i, s, a), jnp.zeros(())
            return s_next, (s_next, a, p_done)

        def policy_step(s, _):
            return transition(s, fns.policy(s))

        s_mid, (states, actions, p_done) = jax.lax.scan(transition, state, plan, unroll=True)
        if horizon > n_planned:
            _, (tail_s, tail_a, tail_p) = jax.lax.scan(
                policy_step, s_mid, None, length=horizon - n_planned, unroll=True)
            states = jnp.concatenate([states, tail_s], axis=0)
            actions = jnp.concatenate([actions, tail_a], axis=0)
            p_done = jnp.concatenate([p_done, tail_p], axis=0)
        states = jnp.concatenate([state[None], states], axis=0)
        values = jax.vmap(lambda s: fns.safety_value(critic_i, s))(states)
        if counts:
            values = count_termination(values, p_done, terminal_value)
        return values, actions

    return eqx.filter_vmap(one_member)(models, critics)


def aggregate_members(values, pessimism: str, rank: int = 1):
    """V_max^safe (worst member, the paper) or V_mean^safe (appendix A ablation), per step
    over the members' axis 0. ``rank`` k > 1 (``filter.worst_rank``, not in the paper)
    reads the k-th worst member instead, so eq. (4) fires only where k members agree. A
    non-finite member makes that step NaN (fail closed: a sort would rank it away)."""
    if pessimism == "max":
        if rank == 1:
            return values.max(axis=0)
        kth = jnp.sort(values, axis=0)[-rank]
        return jnp.where(jnp.isfinite(values).all(axis=0), kth, jnp.nan)
    if pessimism == "mean":
        return values.mean(axis=0)
    raise ValueError(f"pessimism must be 'max' or 'mean', got {pessimism!r}")


def in_recovery_set(values, eps_safe: float, pessimism: str = "max", rank: int = 1):
    """Eq. (4): s_t is in S_recovery when the aggregated value reaches eps_safe anywhere
    along the look-ahead. ``values`` is [B, H + 1]. Written as "not below eps_safe" so
    that a NaN safety value counts as triggered: the filter fails closed, never open."""
    return reaches_threshold(aggregate_members(values, pessimism, rank).max(), eps_safe)


def reaches_threshold(worst, eps_safe: float):
    """``worst >= eps_safe`` where a NaN ``worst`` counts as reaching it (fail closed)."""
    return ~(worst < eps_safe)


def safety_filter_objective(plan, horizon: int, state, models, critics, fns: FilterFns,
                            pessimism: str = "max", terminal_value: float | None = None,
                            rank: int = 1, floor: float | None = None):
    """Eq. (5): sum over t' = t..t+H of the aggregated safety value (termination counted
    by :func:`count_termination` when ``terminal_value`` is set; not in the paper). With
    ``floor`` (``filter.excess_only``, not in the paper) each value counts only by its
    excess over it, max(V - floor, 0)."""
    values, _ = rollout_safety_values(plan, horizon, state, models, critics, fns,
                                      terminal_value)
    aggregated = aggregate_members(values, pessimism, rank)
    if floor is not None:
        # a NaN value stays NaN, so the decision still fails closed
        aggregated = jnp.where(aggregated > floor, aggregated - floor,
                               jnp.where(jnp.isnan(aggregated), jnp.nan, 0.0))
    return aggregated.sum()


def optimise_plan(init_plan, horizon: int, state, models, critics, fns: FilterFns,
                  cfg: FilterConfig, low=-1.0, high=1.0, eps_safe: float | None = None):
    """Minimise eq. (5) over the planned actions, kept in the box [low, high].

    ``cfg.optimizer`` "sgd" (the paper: ``cfg.optimization_steps`` projected gradient
    steps of size ``cfg.learning_rate``) or "adam" return the lowest-objective iterate
    seen (the initial plan included), so the result never scores worse than the start;
    "search" is :func:`step_size_search`. With ``cfg.proximity`` > 0 (not in the paper)
    the minimised objective is eq. (5) + proximity * ||u - init_plan||^2; with
    ``cfg.excess_only`` (not in the paper) eq. (5) counts each value's excess over
    ``eps_safe`` only. Returns (plan, its eq. (5) as printed)."""
    def eq5(p, floor=None):
        return safety_filter_objective(p, horizon, state, models, critics, fns,
                                       cfg.pessimism, cfg.terminal_value, cfg.worst_rank,
                                       floor)

    if not (cfg.proximity > 0 or cfg.excess_only):
        return _descend(jax.value_and_grad(eq5), init_plan, cfg, low, high)
    if cfg.excess_only and eps_safe is None:
        raise ValueError("filter.excess_only needs eps_safe, the trigger's threshold")
    floor = eps_safe if cfg.excess_only else None
    plan, _ = _descend(jax.value_and_grad(
        lambda p: eq5(p, floor) + cfg.proximity * jnp.sum((p - init_plan) ** 2)),
        init_plan, cfg, low, high)
    return plan, eq5(plan)


def _descend(objective, init_plan, cfg: FilterConfig, low, high):
    """``cfg.optimizer``'s descent on ``objective`` (a value_and_grad): (plan, value)."""
    if cfg.optimizer == "search":
        return step_size_search(objective, init_plan, cfg, low, high)
    opt = optax.adam(cfg.learning_rate) if cfg.optimizer == "adam" else optax.sgd(
        cfg.learning_rate)

    def step(carry, _):
        plan, opt_state, best_plan, best_val = carry
        val, grad = objective(plan)
        better = val < best_val
        best_plan = jnp.where(better, plan, best_plan)
        best_val = jnp.where(better, val, best_val)
        updates, opt_state = opt.update(grad, opt_state)
        plan = jnp.clip(optax.apply_updates(plan, updates), low, high)
        return (plan, opt_state, best_plan, best_val), val

    init = (init_plan, opt.init(init_plan), init_plan, jnp.inf)
    (plan, _, best_plan, best_val), _ = jax.lax.scan(
        step, init, None, length=cfg.optimization_steps)
    final_val = objective(plan)[0]
    better = final_val < best_val
    return jnp.where(better, plan, best_plan), jnp.where(better, final_val, best_val)


def search_step_sizes(cfg: FilterConfig):
    """The candidate step sizes of "search": ``cfg.learning_rate`` times 2^k, k from -2
    up, ``cfg.search_candidates`` of them (0.025 .. 3.2 at the defaults)."""
    return cfg.learning_rate * 2.0 ** (jnp.arange(cfg.search_candidates) - 2.0)


def step_size_search(value_and_grad, init_plan, cfg: FilterConfig, low=-1.0, high=1.0):
    """Projected gradient descent on eq. (5) that picks each step's size among
    :func:`search_step_sizes`, all candidates scored (and differentiated) in one batched
    rollout, and stops as soon as no candidate lowers the objective, after at most
    ``cfg.optimization_steps`` iterations.

    Why: a step size fitted to each state converges in a few iterations where a fixed
    one needs many; scoring the candidates in one batched rollout shares the weight reads.
    Measured on quad2d (docs/performance.md) it reaches the lowest objectives, but one
    batched iteration over 8 plans costs ~3.5 plain steps on this CPU, so it is an option,
    not the default. The objective never rises: a candidate is taken only when lower."""
    sizes = search_step_sizes(cfg)
    batched = jax.vmap(value_and_grad)
    v0, g0 = value_and_grad(init_plan)

    def cond(carry):
        i, _, _, _, done = carry
        return (i < cfg.optimization_steps) & ~done

    def body(carry):
        i, plan, val, grad, _ = carry
        candidates = jnp.clip(plan[None] - sizes[:, None, None] * grad[None], low, high)
        vals, grads = batched(candidates)
        k = jnp.argmin(vals)
        better = vals[k] < val
        return (i + 1, jnp.where(better, candidates[k], plan), jnp.where(better, vals[k], val),
                jnp.where(better, grads[k], grad), ~better)

    _, plan, val, _, _ = jax.lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), init_plan, v0, g0, jnp.zeros((), bool)))
    return plan, val


def safety_filter(policy_action, state, models, critics, fns: FilterFns, cfg: FilterConfig,
                  eps_safe: float) -> FilterResult:
    """One decision of Algorithm 1: check eq. (4) for the sampled a_t; when triggered,
    solve eq. (5) and apply u_t. One ``lax.cond``: no planning cost when not triggered."""
    horizon = cfg.horizon
    values, actions = rollout_safety_values(policy_action[None], horizon, state, models,
                                            critics, fns, cfg.terminal_value)
    aggregated = aggregate_members(values, cfg.pessimism, cfg.worst_rank)
    triggered = reaches_threshold(aggregated.max(), eps_safe)
    base_objective = aggregated.sum()
    n_planned = cfg.plan_steps if cfg.base_policy_tail else horizon
    # warm start: the base policy's actions along the members' rollouts
    init_plan = actions.mean(axis=0)[:n_planned].at[0].set(policy_action)

    def plan_branch(_):
        plan, value = optimise_plan(init_plan, horizon, state, models, critics, fns, cfg,
                                    eps_safe=eps_safe)
        return plan[0], value

    def pass_branch(_):
        return policy_action, base_objective

    action, plan_objective = jax.lax.cond(triggered, plan_branch, pass_branch, None)
    # fail closed: a non-finite safety value or plan certifies nothing, so no action is
    # returned (NaN); the host side raises SafetyFilterError before an env or robot sees it
    certified = (jnp.isfinite(aggregated.max()) & jnp.isfinite(plan_objective)
                 & jnp.all(jnp.isfinite(action)))
    return FilterResult(fail_closed(action, certified), triggered, aggregated.max(),
                        base_objective, plan_objective, certified)
