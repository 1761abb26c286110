"""The model-free Lagrangian baselines' update loop and agent (SAC/TD3 x Lagrange/PID).

Per update (OmniSafe's ``DDPG._update`` order): reward critics, cost critic, and every
``critic.policy_delay`` updates the actor and a Polyak step of every target; then the
multiplier steps on J_c, the mean cost of the last ``lagrange.window`` episodes. An
episode's updates (``train.updates_per_step`` per env step it collected) run after it in
jitted chunks of ``CHUNK`` scanned updates, so every episode length compiles once.
The algorithm's own maths is in ``agents/{sac,td3}_lag/losses.py``.
"""

from __future__ import annotations

import time
from types import ModuleType

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from case_rl.agents.base import ActInfo, check_observation
from case_rl.core.checks import SATURATED, all_finite
from case_rl.core.lagrangian import (
    LagrangeState,
    PIDGains,
    PIDState,
    lagrange_init,
    lagrange_step,
    pid_init,
    pid_step,
)
from case_rl.core.q_critics import init_q, q_regression_loss, q_values
from case_rl.errors import InputError, TrainingDivergedError
from case_rl.models.networks import apply_mlp, polyak_update

CHUNK = 50  # updates per jitted call


class OffPolicyParams(eqx.Module):
    actor: eqx.nn.MLP
    actor_target: eqx.nn.MLP
    q: eqx.nn.MLP  # the clipped double-Q pair, stacked
    q_target: eqx.nn.MLP
    qc: eqx.nn.MLP  # the cost critic (a stack of one)
    qc_target: eqx.nn.MLP
    multiplier: LagrangeState | PIDState
    env_steps: jnp.ndarray  # env steps collected so far
    updates: jnp.ndarray  # critic updates so far (the policy delay counts them)
    recent_costs: jnp.ndarray  # [window] episode costs, newest last
    episodes: jnp.ndarray  # episodes seen (how many of recent_costs are filled)


def _adam(lr: float, clip: float):
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))


def _mean_recent_cost(p: OffPolicyParams):
    w = p.recent_costs.shape[0]
    filled = jnp.arange(w) >= w - jnp.minimum(p.episodes, w)
    return jnp.sum(jnp.where(filled, p.recent_costs, 0.0)) / jnp.maximum(filled.sum(), 1)


def multiplier_step(state, mean_cost, cost_limit: float, cfg):
    if isinstance(state, PIDState):
        lc = cfg.lagrange
        gains = PIDGains(lc.kp, lc.ki, lc.kd, lc.ema_p, lc.ema_d, lc.sum_norm, lc.diff_norm,
                         lc.penalty_max)
        return pid_step(state, mean_cost, cost_limit, gains)
    return lagrange_step(state, mean_cost, cost_limit, cfg.lagrange.learning_rate,
                         cfg.lagrange.upper_bound)


def offpolicy_update(params: OffPolicyParams, opts, batch, key, cfg, losses: ModuleType,
                     cost_limit: float):
    """One update on one minibatch; returns (params, opts, metrics)."""
    c = cfg.critic
    k_r, k_a = jax.random.split(key)
    y = jax.lax.stop_gradient(losses.reward_target(params, batch, k_r, cfg))
    y_c = jax.lax.stop_gradient(losses.cost_target(params, batch, cfg))
    q_loss, g_q = eqx.filter_value_and_grad(q_regression_loss)(
        params.q, batch["obs"], batch["act"], y)
    # the cost critic learns on the applied action; the reward critic on batch["act"],
    # which Recovery RL sets to the task policy's proposal
    cost_act = batch.get("cost_act", batch["act"])
    qc_loss, g_qc = eqx.filter_value_and_grad(q_regression_loss)(
        params.qc, batch["obs"], cost_act, y_c)
    opt = _adam(c.learning_rate, c.grad_clip)
    upd, q_opt = opt.update(g_q, opts["q"], eqx.filter(params.q, eqx.is_array))
    q = eqx.apply_updates(params.q, upd)
    upd, qc_opt = opt.update(g_qc, opts["qc"], eqx.filter(params.qc, eqx.is_array))
    qc = eqx.apply_updates(params.qc, upd)
    params = eqx.tree_at(lambda p: (p.q, p.qc, p.updates), params, (q, qc, params.updates + 1))

    lam = params.multiplier.multiplier
    a_opt = _adam(cfg.actor.learning_rate, c.grad_clip)
    keep = 1.0 - c.tau  # polyak_update's weight on the old target

    def delayed(args):  # the actor step and a Polyak step of every target
        arrays, pi_opt = args
        p = eqx.combine(arrays, static)
        pi_loss, g_pi = eqx.filter_value_and_grad(losses.actor_loss)(
            p.actor, p, batch["obs"], lam, k_a, cfg)
        upd, pi_opt = a_opt.update(g_pi, pi_opt, eqx.filter(p.actor, eqx.is_array))
        actor = eqx.apply_updates(p.actor, upd)
        p = eqx.tree_at(
            lambda p: (p.actor, p.actor_target, p.q_target, p.qc_target), p,
            (actor, polyak_update(p.actor_target, actor, keep),
             polyak_update(p.q_target, p.q, keep), polyak_update(p.qc_target, p.qc, keep)))
        return eqx.filter(p, eqx.is_array), pi_opt, pi_loss

    def skip(args):
        arrays, pi_opt = args
        return arrays, pi_opt, jnp.full((), jnp.nan)

    arrays, static = eqx.partition(params, eqx.is_array)
    # lax.cond runs one branch: the skipped half of the updates costs nothing
    arrays, pi_opt, pi_loss = jax.lax.cond(params.updates % c.policy_delay == 0, delayed,
                                           skip, (arrays, opts["actor"]))
    params = eqx.combine(arrays, static)

    # the multiplier: once per update (OmniSafe: per env step), after its warm-up
    new_mult = multiplier_step(params.multiplier, _mean_recent_cost(params), cost_limit, cfg)
    active = params.env_steps >= cfg.lagrange.warmup_steps
    mult = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new_mult,
                                  params.multiplier)
    params = eqx.tree_at(lambda p: p.multiplier, params, mult)
    metrics = {"value_loss": q_loss, "safety_loss": qc_loss, "actor_loss": pi_loss,
               "cost_return": q_values(params.qc, batch["obs"], cost_act)[0].mean()}
    return params, {"q": q_opt, "qc": qc_opt, "actor": pi_opt}, metrics


def update_chunk(params, opts, batches, keys, n_active, cfg, losses, cost_limit):
    """``CHUNK`` updates in one scan; those at index >= ``n_active`` leave the state as it
    was (the last chunk of an episode is padded, so one shape serves every length).
    Also returns, per part (critics, actor, lambda), the index of the first update whose
    losses, parameters or outputs on its batch went non-finite (``CHUNK`` if none)."""
    arrays, static = eqx.partition(params, eqx.is_array)

    def body(carry, xs):
        arrays, opts, last = carry
        batch, key, i = xs
        p, o, m = offpolicy_update(eqx.combine(arrays, static), opts, batch, key, cfg,
                                   losses, cost_limit)
        on = i < n_active
        # an update that skipped the actor (policy delay) reports the last actor loss
        m["actor_loss"] = jnp.where(jnp.isnan(m["actor_loss"]), last["actor_loss"],
                                    m["actor_loss"])
        # finite weights can still be absurd: the updated networks' outputs are checked too
        obs = batch["obs"]
        finite = jnp.stack([
            all_finite((p.q, p.qc, m["value_loss"], m["safety_loss"],
                        q_values(p.q, obs, batch["act"]), q_values(p.qc, obs, batch["act"]))),
            all_finite((p.actor, m["actor_loss"])) & jnp.all(
                jnp.abs(apply_mlp(p.actor, obs)) < SATURATED),
            all_finite(p.multiplier)]) | ~on
        pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(on, x, y), a, b)  # noqa: E731
        return (pick(eqx.filter(p, eqx.is_array), arrays), pick(o, opts), pick(m, last)), finite

    zero = {k: jnp.zeros(()) for k in ("value_loss", "safety_loss", "actor_loss", "cost_return")}
    (arrays, opts, metrics), finite = jax.lax.scan(
        body, (arrays, opts, zero), (batches, keys, jnp.arange(keys.shape[0])))
    first_bad = jnp.where(finite.all(0), keys.shape[0], jnp.argmin(finite, axis=0))
    return eqx.combine(arrays, static), opts, metrics, first_bad


DIVERGENCE_PARTS = ("critics", "actor", "lambda")  # their order within one update


def decide(params: OffPolicyParams, obs, key, explore: bool, cfg, losses, start: int):
    """The action: uniform random before ``train.start_learning_steps`` (OmniSafe's warm-up),
    then the algorithm's exploration rule, or its mean action when not exploring."""
    k_pol, k_rand = jax.random.split(key)
    if not explore:
        return losses.mean_action(params.actor, obs, cfg)
    a = losses.explore_action(params.actor, obs, k_pol, cfg)
    rand = jax.random.uniform(k_rand, a.shape, minval=-1.0, maxval=1.0)
    return jnp.where(params.env_steps < start, rand, a)


class OffPolicyAgent:
    """State of a SAC/TD3-Lagrangian/PID learner; the maths is in the functions above."""

    buffer_members = 1  # no bootstrap weights

    def __init__(self, cfg, obs_dim: int, act_dim: int, episode_steps: int,
                 losses: ModuleType, task_actions: str = "act", key=None,
                 cost_members: int = 1):
        """``task_actions="policy_act"``: the reward critic and actor learn from the task
        policy's proposals, the cost critic from the applied actions (Recovery RL)."""
        self.cfg, self.obs_dim, self.act_dim, self.losses = cfg, obs_dim, act_dim, losses
        self.task_actions = task_actions
        # J_c is an episode's cost; the limit is given per 1 000 steps (OmniSafe's tasks)
        self.cost_limit = float(cfg.lagrange.cost_limit) * episode_steps / 1000.0
        key = jax.random.PRNGKey(cfg.train.seed) if key is None else key
        k_a, k_q, k_c, self.key = jax.random.split(key, 4)
        c = cfg.critic
        actor = losses.init_actor(k_a, obs_dim, act_dim, cfg)
        q = init_q(k_q, 2, obs_dim, act_dim, c.hidden_units, c.hidden_layers, c.activation)
        qc = init_q(k_c, cost_members, obs_dim, act_dim, c.hidden_units, c.hidden_layers,
                    c.activation)
        lc = cfg.lagrange
        mult = pid_init(lc.multiplier_init, lc.d_delay) if hasattr(lc, "kp") else \
            lagrange_init(lc.multiplier_init, lc.learning_rate)
        i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
        self.params = OffPolicyParams(actor, actor, q, q, qc, qc, mult, i32(0), i32(0),
                                      jnp.zeros((lc.window,), jnp.float32), i32(0))
        opt = _adam(c.learning_rate, c.grad_clip)
        self.opt_states = {
            "q": opt.init(eqx.filter(q, eqx.is_array)),
            "qc": opt.init(eqx.filter(qc, eqx.is_array)),
            "actor": _adam(cfg.actor.learning_rate, c.grad_clip).init(
                eqx.filter(actor, eqx.is_array))}
        self._decide = eqx.filter_jit(decide)
        self._chunk = eqx.filter_jit(update_chunk)

    # -- Agent protocol ---------------------------------------------------------------
    def act(self, obs, explore: bool = True, use_filter: bool = True):
        obs = check_observation(obs, self.obs_dim)
        self.key, sub = jax.random.split(self.key)
        a = np.asarray(self._decide(self.params, obs, sub, explore, self.cfg, self.losses,
                                    self.cfg.train.start_learning_steps), np.float64)
        return a, a, ActInfo(False, float("nan"))  # no mechanism replaces the action

    def safety_active(self, episode: int) -> bool:
        return True

    def begin_episode(self) -> None:
        pass

    def lagrange_multiplier(self) -> float:
        return float(self.params.multiplier.multiplier)

    def decision(self, use_filter: bool):
        params, cfg, losses = self.params, self.cfg, self.losses

        def act(obs):
            a = losses.mean_action(params.actor, obs, cfg)
            return a, a, jnp.zeros((), bool), jnp.full((), jnp.nan)

        return act

    def update(self, buffer, fresh: dict | None = None) -> dict[str, float]:
        """Count the episode just collected, then ``updates_per_step`` updates per step of it
        once ``train.start_learning_steps`` steps are in the buffer."""
        if fresh is None:
            raise InputError("the off-policy agents count env steps from the episode just "
                             "collected: pass it as fresh=")
        n_new = len(fresh["obs"])
        p = self.params
        p = eqx.tree_at(lambda p: (p.env_steps, p.recent_costs, p.episodes), p, (
            p.env_steps + n_new,
            jnp.roll(p.recent_costs, -1).at[-1].set(float(np.sum(fresh["cost"]))),
            p.episodes + 1))
        self.params = p
        out = {"lagrange_multiplier": self.lagrange_multiplier()}
        if int(p.env_steps) < self.cfg.train.start_learning_steps:
            return out
        t0 = time.perf_counter()
        n = max(1, int(round(n_new * self.cfg.train.updates_per_step)))
        chunks = -(-n // CHUNK)
        batches = buffer.sample(self.cfg.critic.batch_size, batches=chunks * CHUNK)
        if self.task_actions == "policy_act":
            batches["cost_act"], batches["act"] = batches["act"], batches["policy_act"]
        batches = {k: jnp.asarray(v.reshape((chunks, CHUNK) + v.shape[1:]))
                   for k, v in batches.items() if k != "policy_act"}
        params, opts = self.params, self.opt_states
        for i in range(chunks):  # a host loop over chunks of CHUNK scanned updates
            self.key, sub = jax.random.split(self.key)
            keys = jax.random.split(sub, CHUNK)
            params, opts, metrics, first_bad = self._chunk(
                params, opts, {k: v[i] for k, v in batches.items()}, keys,
                jnp.asarray(min(CHUNK, n - i * CHUNK)), self.cfg, self.losses, self.cost_limit)
            first_bad = np.asarray(first_bad)
            if first_bad.min() < CHUNK:  # the part that broke first is the one to name
                j = int(np.argmin(first_bad))  # ties: the earlier part of the update
                part = DIVERGENCE_PARTS[j]
                lr = {"critics": "critic.learning_rate", "actor": "actor.learning_rate",
                      "lambda": "the lagrange section's rates"}[part]
                raise TrainingDivergedError(
                    f"{part}: non-finite loss, parameters or outputs in update "
                    f"{i * CHUNK + int(first_bad[j]) + 1} of {n}; lower {lr}")
        self.params, self.opt_states = params, opts  # only a finite update is kept
        out.update({k: float(v) for k, v in jax.device_get(metrics).items()})
        out["lagrange_multiplier"] = self.lagrange_multiplier()
        out["time_updates"] = time.perf_counter() - t0
        return out


def make_agent_with(losses: ModuleType):
    def make_agent(cfg, obs_dim: int, act_dim: int, spec) -> OffPolicyAgent:
        return OffPolicyAgent(cfg, obs_dim, act_dim, episode_length(cfg, spec), losses)

    return make_agent


def episode_length(cfg, spec) -> int:
    """The episode length the cost limit (per 1 000 steps) is scaled to: the run's cap."""
    return int(cfg.train.max_episode_steps or spec.episode_steps)
