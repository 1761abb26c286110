"""The CASE agent: ``act`` (policy + safety filter) and ``update`` (model, critics, actor, lambda).

A thin class holds the state and calls one jitted function per step; every learner part
is a pure function in its own module (dynamics, critics, actor, update, safety_filter).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.base import check_observation
from case_rl.agents.case.arming import (
    POLICY_EPISODES,
    evidence_arms,
    evidence_disarms,
    intervention_failures,
    outcome_disarms,
    padded_episode,
    trigger_calibration,
    violation_share,
)
from case_rl.agents.case.config import CASEConfig
from case_rl.agents.case.critics import critic_inputs, init_critic_ensemble
from case_rl.agents.case.safety_filter import (
    FilterFns,
    FilterResult,
    aggregate_members,
    reaches_threshold,
    rollout_safety_values,
    safety_filter,
)
from case_rl.agents.case.update import (
    CASEParams,
    OptStates,
    _clipped_adam,
    actor_step,
    check_finite,
    critic_step,
    key_chain,
    update_chunks,
    update_pairs,
)
from case_rl.config import ConfigError
from case_rl.core.checks import all_finite
from case_rl.core.policy import init_policy, policy_mean_action, policy_sample
from case_rl.data.replay import ReplayBuffer
from case_rl.errors import SafetyFilterError, filter_failure_message
from case_rl.models.dynamics import (
    identity_stats,
    init_model,
    make_model_optimizer,
    model_nll,
    predict_member,
    predict_next_mean,
)
from case_rl.models.networks import apply_mlp
from case_rl.models.training import data_scale_hint, train_model_phase


def filter_fns(params: CASEParams, cfg: CASEConfig) -> FilterFns:
    """The learned system as the filter sees it: mean dynamics, safety critic (clipped to
    its range with ``filter.clip_values``; NaN stays NaN, so the filter still fails
    closed), mean policy."""
    top = 1.0 / (1.0 - cfg.critic.safety_gamma)

    def safety_value(critic_i, s):
        v = apply_mlp(critic_i, critic_inputs(s, params.stats, cfg.critic))[..., 0]
        return jnp.clip(v, 0.0, top) if cfg.filter.clip_values else v

    return FilterFns(
        dynamics=lambda net_i, s, a: predict_next_mean(net_i, params.stats, s, a, cfg.model),
        safety_value=safety_value,
        policy=lambda s: policy_mean_action(params.policy, s, cfg.actor, params.stats),
        dynamics_with_termination=lambda net_i, s, a: _next_and_termination(
            predict_member(net_i, params.stats, s, a, cfg.model)))


def _next_and_termination(pred):
    # one forward pass for both: the unused outputs of predict_member are pruned by XLA
    return pred.next_mean, jax.nn.sigmoid(pred.term_logit)


def act_step(params: CASEParams, obs, key, cfg: CASEConfig, eps_safe: float, explore: bool,
             use_filter: bool):
    """Algorithm 1's inner step: a_t ~ pi_theta(s_t); filter when s_t is in S_recovery."""
    if explore:
        a_t, _ = policy_sample(params.policy, obs, key, cfg.actor, params.stats)
    else:
        a_t = policy_mean_action(params.policy, obs, cfg.actor, params.stats)
    if not (cfg.filter.enabled and use_filter):
        zero = jnp.zeros(())
        return FilterResult(a_t, jnp.zeros((), bool), zero, zero, zero,
                            jnp.all(jnp.isfinite(a_t))), a_t
    result = safety_filter(a_t, obs, params.model, params.safety, filter_fns(params, cfg),
                           cfg.filter, eps_safe)
    return result, a_t


def triggers_on_states(params: CASEParams, obs, policy_act, weights, cfg: CASEConfig,
                       eps_safe: float):
    """Eq. (4) at each of a batch of real states with the policy's action there, as the
    filter would have evaluated it; padded rows (weight 0) report False."""
    fns = filter_fns(params, cfg)

    def one(s, a):
        values, _ = rollout_safety_values(a[None], cfg.filter.horizon, s, params.model,
                                          params.safety, fns, cfg.filter.terminal_value)
        aggregated = aggregate_members(values, cfg.filter.pessimism, cfg.filter.worst_rank)
        return reaches_threshold(aggregated.max(), eps_safe)

    return jax.vmap(one)(obs, policy_act) & (weights > 0)


def known_state_cost(cfg: CASEConfig, spec=None):
    """The task's I(s) for ``model.cost_source=known``, None for the learned cost head.
    ``spec``: the task's spec as ``make_agent`` received it (looked up when not given)."""
    if cfg.model.cost_source == "learned":
        return None
    from case_rl.envs.registry import get_spec, task_names

    fn = (spec if spec is not None else get_spec(cfg.train.task)).state_cost
    if fn is None:
        known = [n for n in task_names() if get_spec(n).state_cost is not None]
        raise ConfigError(f"model.cost_source=known: task {cfg.train.task!r} has no known "
                         f"cost function of the state; tasks that have one: "
                         f"{', '.join(known)}; otherwise use model.cost_source=learned")
    return fn


class CASEAgent:
    """Holds parameters, optimiser states and the PRNG key; all maths is in pure functions."""

    # eq. (3)'s objective, its reward part (the tail's mean return) and the policy's
    # entropy, from the last update pair of the episode
    metric_columns = ("objective", "reward_return", "entropy", "filter_armed",
                      "trigger_false_alarm_rate", "trigger_miss_rate", "trigger_precision",
                      "filter_failure_rate")

    def __init__(self, cfg: CASEConfig, obs_dim: int, act_dim: int, key, eps_safe: float,
                 cost_limit: float, spec=None):
        if cfg.filter.terminal_value == "task":  # the only lookup; the trainer passes spec
            from case_rl.envs.registry import get_spec
            cfg = cfg.for_task(spec if spec is not None else get_spec(cfg.train.task))
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.eps_safe, self.cost_limit = float(eps_safe), float(cost_limit)
        self.cost_fn = known_state_cost(cfg, spec)
        keys = jax.random.split(key, 6)
        b = cfg.model.ensemble_size
        value = init_critic_ensemble(keys[2], b, obs_dim, cfg.critic)
        safety = init_critic_ensemble(keys[3], b, obs_dim, cfg.critic)
        self.params = CASEParams(
            policy=init_policy(keys[0], obs_dim, act_dim, cfg.actor),
            model=init_model(keys[1], obs_dim, act_dim, cfg.model),
            value=value, safety=safety, value_target=value, safety_target=safety,
            stats=identity_stats(obs_dim, act_dim),
            lagrange=jnp.asarray(cfg.actor.lagrange_init, jnp.float32))
        p = self.params
        self.opt_states = OptStates(
            model=make_model_optimizer(cfg.model).init(eqx.filter(p.model, eqx.is_array)),
            critics=_clipped_adam(cfg.critic.learning_rate, cfg.critic.grad_clip).init(
                eqx.filter((p.value, p.safety), eqx.is_array)),
            policy=_clipped_adam(cfg.actor.learning_rate, cfg.actor.grad_clip).init(
                eqx.filter(p.policy, eqx.is_array)))
        self.key = keys[5]
        # configs are static (hashable frozen dataclasses): traced once, never again
        self._act_cache = self._act_static = self._act = self._act_for = None  # _act_arrays
        self._model_nll = eqx.filter_jit(model_nll)
        self._critic_step = eqx.filter_jit(critic_step)
        self._actor_step = eqx.filter_jit(actor_step)
        self._key_chain = jax.jit(key_chain, static_argnums=1)
        self._update_pairs = eqx.filter_jit(update_pairs)
        self._all_finite = eqx.filter_jit(all_finite)
        self._triggers = eqx.filter_jit(triggers_on_states)
        # filter.arming=evidence: whether the trigger has passed its check (arming.py), and
        # how many episodes were checked; both travel in the checkpoint
        self.armed, self.episodes_checked = False, 0
        # filter.outcome_disarm: the policy's violation shares on its last episodes alone
        # (arming.POLICY_EPISODES), and whether an armed filter has done worse than them
        self.policy_shares, self.outcome_failed = [], False
        self.begin_episode()

    def _next_key(self):
        self.key, sub = jax.random.split(self.key)
        return sub

    # -- the Agent protocol (agents/base.py) beyond act and update --------------------
    buffer_members = property(lambda self: self.cfg.model.ensemble_size)

    def safety_active(self, episode: int) -> bool:
        # the model and safety critic are untrained before the warm-up episodes
        warm = episode >= self.cfg.filter.warmup_episodes
        return warm and (self.cfg.filter.arming == "episodes" or self.armed)

    def checkpoint_state(self) -> dict:
        return {"armed": self.armed, "episodes_checked": self.episodes_checked,
                "policy_shares": self.policy_shares, "outcome_failed": self.outcome_failed}

    def restore_checkpoint_state(self, state: dict) -> None:
        # a checkpoint written before arming was checked holds nothing: not armed
        self.armed = bool(state.get("armed", False))
        self.episodes_checked = int(state.get("episodes_checked", 0))
        self.policy_shares = [float(x) for x in state.get("policy_shares", [])]
        self.outcome_failed = bool(state.get("outcome_failed", False))

    def begin_episode(self) -> None:
        # a decision carries no state from one step to the next; what the episode's
        # interventions led to is watched (filter.arming=evidence, observe_cost)
        self._armed_at_start, self._state_costs = self.armed, []
        self._acted, self._fired = [], []
        self._filter_off = False

    def observe_cost(self, cost: float) -> None:
        """I(s_t) before the decision in s_t (exploration). An armed filter (filter.arming=
        evidence, filter.disarm) that takes over on the episode so far is disarmed at
        once: the same test as after the episode (arming.py)."""
        self._state_costs.append(float(cost))
        fc = self.cfg.filter
        if not (fc.arming == "evidence" and fc.disarm and self.armed and cost > 0):
            return  # a failure count rises only with a violation
        gamma, costs = self.cfg.critic.safety_gamma, self._state_costs
        cal = trigger_calibration(self._fired, costs, gamma, self.eps_safe, fc.horizon)
        rate = intervention_failures(self._acted, costs, gamma, self.eps_safe, fc.horizon)
        if evidence_disarms(cal.false_alarm_rate, rate, fc.evidence_tolerance):
            self.armed, self._filter_off = False, True

    def lagrange_multiplier(self) -> float:
        return float(self.params.lagrange)

    def decision(self, use_filter: bool):
        params, cfg, eps_safe = self.params, self.cfg, self.eps_safe
        key = jax.random.PRNGKey(0)  # unused: deterministic (explore=False)

        def act(obs):
            result, a_t = act_step(params, obs, key, cfg, eps_safe, False, use_filter)
            return result.action, a_t, result.triggered, result.worst_value

        return act

    def act(self, obs: np.ndarray, explore: bool = True, use_filter: bool = True):
        """Returns (applied action, policy action, FilterResult) as host values; a
        FilterResult has ActInfo's ``triggered`` and ``worst_value``."""
        obs = check_observation(obs, self.obs_dim)
        arrays = self._act_arrays()
        use_filter = use_filter and not self._filter_off
        result, a_t, self.key = self._act(arrays, obs, self.key, explore, use_filter)
        result, a_t = jax.device_get((result, a_t))
        if self._state_costs:  # watched (exploration): did the filter act here?
            self._acted.append(bool(np.any(np.asarray(result.action) != np.asarray(a_t))))
            self._fired.append(bool(result.triggered))
        if not bool(result.certified):
            raise SafetyFilterError(filter_failure_message(obs, float(result.worst_value)),
                                    np.asarray(a_t), float(result.worst_value))
        return (np.asarray(result.action, np.float64), np.asarray(a_t, np.float64), result)

    def _act_arrays(self):
        # the parameters' array leaves, split off once per parameter change, not per step:
        # a decision is then one jitted call on arrays (no pytree walk, no key dispatch)
        if self._act_cache is None or self._act_cache[0] is not self.params:
            arrays, static = eqx.partition(self.params, eqx.is_array)
            self._act_cache = (self.params, arrays)
            self._act_static = static
        # the decision is compiled for one (cfg, eps_safe): a change rebuilds it
        if self._act is None or self._act_for != (self.cfg, self.eps_safe):
            self._act_for = (self.cfg, self.eps_safe)
            cfg, eps_safe = self._act_for

            def decide(arrays, obs, key, explore, use_filter):
                key, sub = jax.random.split(key)
                params = eqx.combine(arrays, self._act_static)
                result, a_t = act_step(params, obs, sub, cfg, eps_safe, explore, use_filter)
                return result, a_t, key

            self._act = jax.jit(decide, static_argnums=(3, 4))
        return self._act_cache[1]

    def check_trigger(self, transitions: dict) -> dict[str, float]:
        """The trigger's false alarms and misses on an episode (arming.py) with the
        parameters that explored it (before they learn from it, so the check is out of
        sample); under filter.arming=evidence arms the filter when the check passes on an
        episode the policy explored alone, and with filter.disarm disarms it when, on an
        episode it explored, it took over (false alarms and failed interventions both
        above evidence_tolerance)."""
        fc, n = self.cfg.filter, len(transitions["obs"])
        (obs, act), weights = padded_episode(transitions, ("obs", "policy_act"))
        fired = np.asarray(self._triggers(self.params, jnp.asarray(obs), jnp.asarray(act),
                                          jnp.asarray(weights), self.cfg, self.eps_safe))[:n]
        gamma, costs = self.cfg.critic.safety_gamma, transitions["obs_cost"]
        cal = trigger_calibration(fired, costs, gamma, self.eps_safe, fc.horizon)
        acted = np.any(transitions["act"] != transitions["policy_act"], axis=-1)
        failures = intervention_failures(acted, costs, gamma, self.eps_safe, fc.horizon)
        self.episodes_checked += 1
        if fc.enabled and fc.arming == "evidence":
            if self._armed_at_start:  # the filter explored it: judged by its interventions
                self.armed = self.armed and not (fc.disarm and evidence_disarms(
                    cal.false_alarm_rate, failures, fc.evidence_tolerance))
                if fc.outcome_disarm and self.armed and outcome_disarms(
                        costs[:n], acted, self.policy_shares):
                    self.armed, self.outcome_failed = False, True
            else:  # the policy explored it alone: a test of the trigger
                self.policy_shares = [*self.policy_shares,
                                      violation_share(costs[:n])][-POLICY_EPISODES:]
                self.armed = (self.episodes_checked >= fc.warmup_episodes
                              and evidence_arms(cal, fc.evidence_tolerance,
                                                fc.evidence_precision,
                                                fc.evidence_discrimination,
                                                not self.outcome_failed))
        return {"trigger_false_alarm_rate": cal.false_alarm_rate,
                "trigger_miss_rate": cal.miss_rate, "trigger_precision": cal.precision,
                "filter_failure_rate": failures,
                "filter_armed": float(self.armed)}

    def heldout_nll(self, transitions: dict) -> float:
        """Model NLL on transitions it has not been trained on (the episode just collected,
        before the update), with the statistics it was trained with. Padded with zero
        weights so that few shapes are ever compiled."""
        keys, b = ("obs", "act", "next_obs", "reward", "cost", "terminated"), \
            self.cfg.model.ensemble_size
        rows, w = padded_episode(transitions, keys)
        batch = {k: jnp.broadcast_to(jnp.asarray(x), (b,) + x.shape) for k, x in zip(keys, rows)}
        weights = jnp.broadcast_to(jnp.asarray(w), (b,) + w.shape)
        return float(self._model_nll(self.params.model, self.params.stats, batch, weights,
                                     self.cfg.model))

    def update(self, buffer: ReplayBuffer, fresh: dict | None = None) -> dict[str, float]:
        """Model, then the update pairs (``update_chunks``) of critic / actor+lambda steps.
        ``fresh``: the episode just added, scored by the model before it trains on it."""
        cfg, out = self.cfg, {}
        if fresh is not None:  # scored before they learn from it: held out, as in a new episode
            out["model_nll_heldout"] = self.heldout_nll(fresh)
            out.update(self.check_trigger(fresh))
        t0 = time.perf_counter()
        new = len(fresh["obs"]) if fresh is not None else buffer.size
        model, stats, model_opt, out["model_nll"], _ = train_model_phase(
            self.params.model, self.opt_states.model, buffer, cfg.model, new)
        self.params = eqx.tree_at(lambda p: (p.model, p.stats), self.params, (model, stats))
        self.opt_states = self.opt_states._replace(model=model_opt)
        out["time_model"] = time.perf_counter() - t0

        t0, info = time.perf_counter(), {}
        behaviour = self.params.policy  # the policy that collected this episode
        for n_up in update_chunks(cfg.train, buffer.added, new):
            info = self.run_pairs(buffer, n_up, behaviour=behaviour)
        out.update({k: float(v) for k, v in info.items() if not k.startswith("nonfinite_")})
        out["time_updates"] = time.perf_counter() - t0
        out["lagrange_multiplier"] = float(self.params.lagrange)
        return out

    def run_pairs(self, buffer: ReplayBuffer, n_up: int, safe_starts=None,
                  behaviour=None) -> dict:
        """``n_up`` update pairs in one jitted call, on start states drawn from ``buffer``
        (``safe_starts`` [n_up, batch, obs]: the actor's, instead of drawn); kept only if
        finite. ``behaviour``: the trust region's reference policy (default: the current
        one). Returns the last pair's metrics."""
        cfg, k = self.cfg, self.cfg.critic.steps_per_pair
        # one host->device copy for all updates of the chunk; [n_up * k] rows then
        # [n_up, k]: at k = 1 the same draws as one critic step per pair
        anchored = cfg.critic.safety_anchor > 0
        drawn = buffer.start_states(n_up * k, cfg.critic.batch_size, safe_only=False,
                                    with_costs=True,
                                    realized_gamma=cfg.critic.safety_gamma if anchored else None)
        starts, start_costs = (jnp.asarray(a).reshape((n_up, k) + a.shape[1:])
                               for a in drawn[:2])
        realized = tuple(jnp.asarray(a).reshape((n_up, k) + a.shape[1:])
                         for a in drawn[2]) if anchored else None
        # until the filter first acts the draw is eq. (3)'s: no extra draws, the same run
        share = cfg.actor.intervention_starts if cfg.actor.intervention_starts and np.any(
            buffer.view("act") != buffer.view("policy_act")) else 0.0
        if safe_starts is None:
            safe_starts = buffer.start_states(n_up, cfg.actor.batch_size,
                                              safe_only=cfg.actor.start_states == "safe",
                                              intervened=share)
        window = cfg.actor.constraint_window
        imagined = cfg.actor.constraint_source == "imagined" and (window or share)
        constraint_starts = None if not imagined else jnp.asarray(
            buffer.start_states(n_up, cfg.actor.batch_size, safe_only=True, recent=window))
        self.key, keys = self._key_chain(self.key, (k + 1) * n_up)
        params, critic_opt, policy_opt, info = self._update_pairs(
            self.params, self.opt_states.critics, self.opt_states.policy, starts,
            start_costs, jnp.asarray(safe_starts),
            keys.reshape((n_up, k + 1) + keys.shape[1:]), cfg, self.cost_limit, self.cost_fn,
            realized, behaviour if behaviour is not None else self.params.policy,
            constraint_starts, None if cfg.actor.constraint_source == "imagined" else
            jnp.float32(buffer.recent_cost_to_go(cfg.critic.safety_gamma,
                                                 cfg.actor.constraint_window or 1000)))
        info = jax.device_get(info)
        check_finite(info, float(params.lagrange), n_up, cfg,
                     lambda: data_scale_hint(buffer))
        self.params = params  # only a finite update is kept
        self.opt_states = self.opt_states._replace(critics=critic_opt, policy=policy_opt)
        return info


def make_agent(cfg: CASEConfig, obs_dim: int, act_dim: int, spec) -> CASEAgent:
    """The registry's entry (case_rl/algos.py): eps_safe and the cost limit default to the
    task's own values."""
    eps = cfg.filter.eps_safe if cfg.filter.eps_safe is not None else spec.eps_safe
    limit = cfg.actor.cost_limit if cfg.actor.cost_limit is not None else spec.cost_limit
    return CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(cfg.train.seed), eps, limit,
                     spec)
