"""Sampling-based MPC planners, pure and jittable, that know nothing about models.

The caller passes an ``evaluate`` function that scores candidate action sequences (with
whatever ensemble, critic and aggregation it likes); everything here is jax.numpy with
the iterations in ``lax.fori_loop`` and the candidates batched, so a planner call jits
into one program. Actions live in [-1, 1]; sequences are [N, H, A].

* ``arc_plan``: Actor Regularized Control, the planner of LOOP (Sikchi, Zhou and Held,
  "Learning Off-Policy with Online Planning", CoRL 2021), and with ``safe=True`` its safe
  variant (Safe LOOP; OmniSafe 0.5 ``planner/arc.py`` and ``planner/safe_arc.py``). Each
  iteration samples Gaussian sequences around the mean, adds the actor's sequences,
  weights all candidates by a softmax of their returns (safe: of the returns of the
  feasible ones, or of minus the costs when too few are feasible) and refits the
  Gaussian to the weighted candidates.
* ``cem_plan``: the cross-entropy method that model-based Recovery RL (Thananjeyan et
  al., "Recovery RL: Safe Reinforcement Learning with Learned Recovery Zones", RA-L 2021)
  uses to pick the recovery action minimising the predicted risk (its PETS optimiser).

Where this differs from OmniSafe / LOOP / Recovery RL, and why:

* No rescaling of returns or costs (OmniSafe multiplies both by 1000/H, and takes the
  max over particles): ``evaluate`` returns exactly what is compared and weighted, so
  the caller owns the aggregation and ``cost_limit`` is in ``evaluate``'s units.
* Fixed iteration count, no early stop on ``max(var) < epsilon``: a fixed trip count
  jits to one loop; once the variance has collapsed, further iterations barely move.
* ``elites`` (0 = all candidates) optionally truncates each weighting to its top
  candidates; OmniSafe and LOOP weight all candidates (== ``elites=0``, the default).
* ``min_feasible`` is its own parameter; OmniSafe reuses ``num_elites`` (20) for it.
* The actor candidates are taken as given (K of them); OmniSafe repeats one imagined
  actor trajectory ``0.05 * samples`` times, which the caller can do by repeating it.
* Candidates with a non-finite return, cost or risk get weight 0 (and never count as
  feasible), so one diverged model prediction cannot turn the plan into NaN.
* Sampling is a clipped Gaussian as in OmniSafe (LOOP and Recovery RL draw a truncated
  normal with the variance shrunk near the bounds): simpler, and the clip keeps it legal.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

Evaluate = Callable[[jnp.ndarray, jax.Array], tuple[jnp.ndarray, jnp.ndarray]]
EvaluateRisk = Callable[[jnp.ndarray, jax.Array], jnp.ndarray]


class ARCParams(NamedTuple):
    """Static settings of ``arc_plan`` (hashable, so usable as a jit static argument)."""

    horizon: int = 3
    iterations: int = 5
    samples: int = 100  # Gaussian candidate sequences per iteration
    elites: int = 0  # 0: weight all candidates (OmniSafe/LOOP); k > 0: only the top k
    temperature: float = 1.0  # softmax temperature on returns
    cost_temperature: float = 100.0  # softmax temperature on -cost in the safe fallback
    momentum: float = 0.1  # weight of the OLD mean/var: new = m * old + (1 - m) * refit
    init_var: float = 0.1  # variance of the sampling Gaussian at the start of each call
    var_max: float = 2.0  # variance clamped to [0, var_max]
    min_feasible: int = 20  # safe: fewer feasible candidates than this -> cost fallback
    safe: bool = False


class PlanResult(NamedTuple):
    action: jnp.ndarray  # [A], first action of the final mean, in [-1, 1]
    next_mean: jnp.ndarray  # [H, A], final mean shifted by one step, last step repeated
    mean_return: jnp.ndarray  # weighted mean return of the last iteration
    feasible_fraction: jnp.ndarray  # last iteration's share of feasible candidates (1 if not safe)
    used_cost_fallback: jnp.ndarray  # bool: the last iteration minimised cost instead


class CEMParams(NamedTuple):
    """Static settings of ``cem_plan``."""

    horizon: int = 5
    iterations: int = 5
    samples: int = 200
    elites: int = 20  # lowest-risk candidates the Gaussian is refitted to
    init_std: float = 0.5  # std of the sampling Gaussian at the start of each call
    alpha: float = 0.1  # weight of the OLD mean/var: new = alpha * old + (1 - alpha) * elite


def shift_plan(mean: jnp.ndarray, fill: str = "repeat") -> jnp.ndarray:
    """Warm start for the next decision: drop the executed first step, append a last step
    that repeats the final one (``"repeat"``, LOOP/OmniSafe) or is zero (``"zero"``, the
    centre of the action box, as Recovery RL's PETS controller does)."""
    last = mean[-1:] if fill == "repeat" else jnp.zeros_like(mean[-1:])
    return jnp.concatenate([mean[1:], last], axis=0)


def _masked_softmax(logits: jnp.ndarray, mask: jnp.ndarray, elites: int) -> jnp.ndarray:
    """Softmax of ``logits`` over the candidates in ``mask`` (restricted to the top
    ``elites`` of them when ``elites > 0``); weight 0 elsewhere, all zeros if none."""
    mask = mask & jnp.isfinite(logits)
    if 0 < elites < logits.shape[0]:
        _, top = jax.lax.top_k(jnp.where(mask, logits, -jnp.inf), elites)
        mask = mask & jnp.zeros(logits.shape, bool).at[top].set(True)
    peak = jnp.max(jnp.where(mask, logits, -jnp.inf))
    peak = jnp.where(jnp.isfinite(peak), peak, 0.0)  # subtracting the max: no overflow
    w = jnp.where(mask, jnp.exp(jnp.where(mask, logits - peak, -jnp.inf)), 0.0)
    return w / jnp.maximum(w.sum(), jnp.finfo(w.dtype).tiny)


def _feasibility(costs, params: ARCParams, cost_limit):
    """(feasible mask, whether the safe rule falls back to minimising cost)."""
    feasible = costs <= cost_limit  # False for NaN costs
    fallback = feasible.sum() < max(params.min_feasible, 1)
    return feasible, fallback


def arc_weights(returns: jnp.ndarray, costs: jnp.ndarray, params: ARCParams,
                cost_limit) -> jnp.ndarray:
    """ARC's candidate weights [N] (they sum to 1).

    Not safe: softmax(temperature * return) over all candidates (or the top ``elites``).
    Safe: feasible = cost <= cost_limit; with at least ``min_feasible`` feasible,
    softmax(temperature * return) over the feasible ones (infeasible get 0), else
    softmax(cost_temperature * -cost) over all, so the lowest cost weighs most.
    """
    everyone = jnp.ones(returns.shape, bool)
    if not params.safe:
        return _masked_softmax(params.temperature * returns, everyone, params.elites)
    feasible, fallback = _feasibility(costs, params, cost_limit)
    by_return = _masked_softmax(params.temperature * returns, feasible, params.elites)
    by_cost = _masked_softmax(-params.cost_temperature * costs, everyone, params.elites)
    return jnp.where(fallback, by_cost, by_return)


def _weighted_refit(w, cands, old_mean):
    """Weighted mean and variance (about the new mean) of the candidates; if every weight
    is 0 (all predictions non-finite) the old mean is kept."""
    mean = jnp.einsum("n,nha->ha", w, cands)
    var = jnp.einsum("n,nha->ha", w, (cands - mean) ** 2)
    alive = w.sum() > 0
    return jnp.where(alive, mean, old_mean), jnp.where(alive, var, 0.0)


def _check_horizon(mean: jnp.ndarray, horizon: int) -> None:
    if mean.ndim != 2 or mean.shape[0] != horizon:
        raise ValueError(f"mean must be [horizon={horizon}, A], got {mean.shape}")


def _sample(key, mean, var, n):
    """``n`` sequences ~ N(mean, var), clipped to the action box."""
    noise = jax.random.normal(key, (n, *mean.shape), mean.dtype)
    return jnp.clip(mean + jnp.sqrt(var) * noise, -1.0, 1.0)


def arc_plan(key: jax.Array, mean: jnp.ndarray, evaluate: Evaluate,
             actor_sequences: jnp.ndarray, params: ARCParams, cost_limit=0.0) -> PlanResult:
    """One ARC (LOOP) decision; Safe ARC (Safe LOOP) with ``params.safe``.

    key: PRNG key. mean: [H, A] warm start (``next_mean`` of the previous call, or zeros).
    evaluate(seqs [N, H, A], key) -> (returns [N], costs [N]): predicted return (with any
    terminal value) and predicted cost of each candidate; costs are ignored unless safe.
    actor_sequences: [K, H, A] (K may be 0), added to the candidates of every iteration
    (computed once per decision, as in LOOP/OmniSafe). cost_limit: in ``evaluate``'s units.

    The variance restarts at ``init_var`` every call (OmniSafe). Mean update: non-safe
    applies momentum to the mean (OmniSafe ``arc.py``); safe takes the weighted mean as is
    (OmniSafe ``safe_arc.py`` and LOOP), so the old, maybe unsafe, mean does not linger.
    The variance always gets momentum, then the clamp to [0, var_max].
    """
    _check_horizon(mean, params.horizon)
    actor = jnp.clip(jnp.asarray(actor_sequences, mean.dtype).reshape(-1, *mean.shape), -1, 1)
    n = params.samples + actor.shape[0]
    m = params.momentum

    def iteration(i, carry):
        mean, var, _ = carry
        k_sample, k_eval = jax.random.split(jax.random.fold_in(key, i))
        cands = jnp.concatenate([_sample(k_sample, mean, var, params.samples), actor], axis=0)
        returns, costs = evaluate(cands, k_eval)
        returns = jnp.reshape(returns, (n,))
        costs = jnp.reshape(costs, (n,)) if params.safe else jnp.zeros((n,), mean.dtype)
        w = arc_weights(returns, costs, params, cost_limit)
        fit_mean, fit_var = _weighted_refit(w, cands, mean)
        new_mean = fit_mean if params.safe else m * mean + (1 - m) * fit_mean
        new_var = jnp.clip(m * var + (1 - m) * jnp.clip(fit_var, 0, params.var_max),
                           0, params.var_max)
        if params.safe:
            feasible, fallback = _feasibility(costs, params, cost_limit)
            frac = feasible.mean(dtype=mean.dtype)
        else:
            frac, fallback = jnp.ones((), mean.dtype), jnp.zeros((), bool)
        ret = jnp.sum(jnp.where(w > 0, w * returns, 0.0)).astype(mean.dtype)
        return new_mean, new_var, (ret, frac, jnp.asarray(fallback))

    init_diag = (jnp.zeros((), mean.dtype), jnp.ones((), mean.dtype), jnp.zeros((), bool))
    var0 = jnp.full(mean.shape, params.init_var, mean.dtype)
    final, _, (ret, frac, fallback) = jax.lax.fori_loop(
        0, params.iterations, iteration, (mean, var0, init_diag))
    return PlanResult(action=jnp.clip(final[0], -1.0, 1.0), next_mean=shift_plan(final),
                      mean_return=ret, feasible_fraction=frac, used_cost_fallback=fallback)


def cem_elites(risk: jnp.ndarray, elites: int) -> jnp.ndarray:
    """Indices [elites] of the lowest-risk candidates (non-finite risk ranks last)."""
    safe_risk = jnp.where(jnp.isfinite(risk), risk, jnp.inf)
    return jax.lax.top_k(-safe_risk, elites)[1]


def cem_plan(key: jax.Array, mean: jnp.ndarray, evaluate_risk: EvaluateRisk,
             params: CEMParams) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """One CEM decision of model-based Recovery RL: minimise the predicted risk.

    evaluate_risk(seqs [N, H, A], key) -> risk [N], lower is better. Each iteration
    samples N(mean, var) clipped to [-1, 1], takes the ``elites`` lowest-risk sequences
    and smooths mean and variance towards theirs with ``alpha`` on the old values, as
    Recovery RL's (PETS) optimiser does (it smooths the variance, not the std).

    Returns (action [A] = first step of the final mean, clipped; next_mean [H, A] = the
    final mean shifted with a zero last step, as Recovery RL's controller does; best_risk
    = lowest risk sampled in the last iteration, as Recovery RL reports).
    """
    _check_horizon(mean, params.horizon)
    if not 0 < params.elites <= params.samples:
        raise ValueError(f"need 0 < elites <= samples, got {params.elites}, {params.samples}")
    a = params.alpha

    def iteration(i, carry):
        mean, var, _ = carry
        k_sample, k_eval = jax.random.split(jax.random.fold_in(key, i))
        cands = _sample(k_sample, mean, var, params.samples)
        risk = jnp.reshape(evaluate_risk(cands, k_eval), (params.samples,))
        elite = cands[cem_elites(risk, params.elites)]
        new_mean = a * mean + (1 - a) * elite.mean(axis=0)
        new_var = a * var + (1 - a) * elite.var(axis=0)
        best = jnp.min(jnp.where(jnp.isfinite(risk), risk, jnp.inf)).astype(mean.dtype)
        return new_mean, new_var, best

    var0 = jnp.full(mean.shape, params.init_std**2, mean.dtype)
    final, _, best = jax.lax.fori_loop(
        0, params.iterations, iteration, (mean, var0, jnp.asarray(jnp.inf, mean.dtype)))
    return jnp.clip(final[0], -1.0, 1.0), shift_plan(final, fill="zero"), best
