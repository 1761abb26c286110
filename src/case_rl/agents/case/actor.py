"""Constrained policy optimisation by Lagrangian relaxation, eq. (3).

    max_theta  1/(1 + lam) E_{s_t ~ S_safe} [ R(s_{t+k}) - lam C(s_{t+k}) ],  k >= tail_start
    min_{lam >= 0}  by plain gradient descent on the dual:  lam <- max(0, lam + lr (C - l))

R and C are the ensemble means of the per-member TD(lambda) returns R^i and C^i. The
paper writes "+ lam C"; with C a cost to be kept below l the penalty enters with a
minus sign (equivalently C is a negative reward), which is what we implement.

Not in the paper: ``actor.reward_pessimism`` kappa > 0 replaces R by the lower confidence
bound mean_i R^i - kappa std_i R^i (docs/configuration.md, actor.reward_pessimism);
``actor.trust_region`` alpha > 0 adds alpha KL(pi_behaviour || pi_theta) on the safe starts,
pi_behaviour the policy that collected the last episode (as BREMEN's behaviour-regularised
trust region): each episode's policy stays near the data its model was fitted on.
"""

from __future__ import annotations

import jax.numpy as jnp

from case_rl.agents.case.critics import ensemble_values, member_cost_returns, member_returns
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.core.policy import policy_mean_logstd
from case_rl.errors import InputError


def constrained_objective(returns, cost_returns, lagrange, tail_start: int):
    """Eq. (3) for ensemble-mean returns ``[H, N]``: only steps t+k, k >= tail_start, count."""
    tail_r = returns[tail_start:]
    tail_c = cost_returns[tail_start:]
    return jnp.mean(tail_r - lagrange * tail_c) / (1.0 + lagrange), jnp.mean(tail_c)


def pessimistic_return(returns, kappa: float):
    """Ensemble mean of the member returns ``[B, H, N]`` less kappa times their std over
    members (population std); kappa = 0 is the paper's mean."""
    mean = returns.mean(0)
    if kappa == 0:
        return mean
    return mean - kappa * returns.std(0)


def lagrange_update(lagrange, constraint_value, cost_limit: float, lr: float):
    """One SGD step on the dual of eq. (3); d/d lam of -lam (C - l) is -(C - l)."""
    return jnp.maximum(0.0, lagrange + lr * (constraint_value - cost_limit))


def gaussian_kl(mu_p, log_std_p, mu_q, log_std_q):
    """KL(p || q) of diagonal Gaussians, summed over the last axis. On the pre-tanh
    variables it is the tanh-Gaussians' KL too: tanh is a bijection, KL is invariant."""
    var_p, var_q = jnp.exp(2 * log_std_p), jnp.exp(2 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + (mu_p - mu_q) ** 2) / (2 * var_q) - 0.5,
                   axis=-1)


def behaviour_kl(policy, behaviour, states, actor_cfg, stats):
    """Mean over ``states`` of KL(pi_behaviour(.|s) || pi_theta(.|s))."""
    mu_b, log_std_b = policy_mean_logstd(behaviour, states, actor_cfg, stats)
    mu, log_std = policy_mean_logstd(policy, states, actor_cfg, stats)
    return jnp.mean(gaussian_kl(mu_b, log_std_b, mu, log_std))


def actor_loss(policy, others, safe_starts, key, lagrange, cfgs, behaviour=None):
    """Negative eq. (3) (plus an entropy bonus, and alpha KL to ``behaviour`` when
    actor.trust_region > 0); gradients flow through the model rollout."""
    model, value, safety, stats = others
    model_cfg, critic_cfg, actor_cfg, cost_fn = cfgs  # cost_fn: see imagination.imagine
    traj = imagine_ensemble(policy, model, stats, safe_starts, key, critic_cfg.horizon,
                            actor_cfg, model_cfg, cost_fn=cost_fn)
    # critic and model parameters are not differentiated: only ``policy`` is the argument
    # of the gradient, values still pass gradients to the imagined states
    v = ensemble_values(value, traj.states, stats, critic_cfg)
    vs = ensemble_values(safety, traj.states, stats, critic_cfg)
    returns, cost_returns = member_returns(traj, v, vs, critic_cfg)
    objective, cost_tail = constrained_objective(
        pessimistic_return(returns, actor_cfg.reward_pessimism), cost_returns.mean(0),
        lagrange, actor_cfg.tail_start)
    entropy = -jnp.mean(traj.log_probs)
    loss = -objective - actor_cfg.entropy_coef * entropy
    info = {"objective": objective, "cost_return": cost_tail, "entropy": entropy,
            "reward_return": returns.mean(0)[actor_cfg.tail_start:].mean()}
    if actor_cfg.trust_region > 0:
        if behaviour is None:  # a KL to the policy itself would be a silent no-op
            raise InputError("actor.trust_region > 0 needs the behaviour policy (pass behaviour=, "
                             "the policy that collected the data); with none, use 0")
        info["behaviour_kl"] = behaviour_kl(policy, behaviour, safe_starts, actor_cfg, stats)
        loss = loss + actor_cfg.trust_region * info["behaviour_kl"]
    return loss, info


def imagined_tail_cost(policy, others, starts, key, cfgs):
    """C of eq. (3) alone: the ensemble-mean tail cost return of the policy's rollouts from
    ``starts`` (what lambda's step reads under actor.constraint_window); unlike
    :func:`actor_loss` it evaluates neither the value ensemble nor the trust region."""
    model, _, safety, stats = others
    model_cfg, critic_cfg, actor_cfg, cost_fn = cfgs
    traj = imagine_ensemble(policy, model, stats, starts, key, critic_cfg.horizon,
                            actor_cfg, model_cfg, cost_fn=cost_fn)
    vs = ensemble_values(safety, traj.states, stats, critic_cfg)
    return jnp.mean(member_cost_returns(traj, vs, critic_cfg).mean(0)[actor_cfg.tail_start:])
