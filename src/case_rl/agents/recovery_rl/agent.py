"""Model-based Recovery RL. The task policy (SAC) proposes a; if Q_risk(s, a) > eps_risk the
recovery planner's action is applied instead: CEM over the ensemble model minimising the
predicted risk of an action sequence, sum_t Q_risk(s_t, a_t) along each member's imagined
trajectory, averaged over members (the authors' MPC cost), warm-started from the last
recovery plan (shifted) and reset at every episode.

Q_risk is a twin critic, pessimistic (max over the pair), trained on the applied actions:
Q_risk(s, a) = c + (1 - c) (1 - d) gamma_risk max_j Q'_risk,j(s', mu(s')) (mu: the task
policy's mean action; the authors sample a' ~ pi(s')). The task policy and its critics learn
on the actions it proposed (the recovery is part of its environment).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.base import ActInfo, check_observation
from case_rl.agents.model_based import ModelBasedSAC, member_rollouts
from case_rl.agents.sac_lag import losses as sac_losses
from case_rl.core.checks import fail_closed
from case_rl.core.planners import CEMParams, cem_plan
from case_rl.core.q_critics import q_values
from case_rl.errors import SafetyFilterError, filter_failure_message


@dataclass(frozen=True)
class RecoveryLosses:
    """SAC's losses with the cost critic replaced by Q_risk's backup."""

    gamma_risk: float

    init_actor = staticmethod(sac_losses.init_actor)
    explore_action = staticmethod(sac_losses.explore_action)
    mean_action = staticmethod(sac_losses.mean_action)
    reward_target = staticmethod(sac_losses.reward_target)
    actor_loss = staticmethod(sac_losses.actor_loss)  # lambda is 0: plain SAC

    def cost_target(self, params, batch, cfg):
        c = batch["cost"]
        next_a = sac_losses.mean_action(params.actor, batch["next_obs"], cfg)
        next_risk = q_risk_of(params.qc_target, batch["next_obs"], next_a)
        # a violation is certain (1); otherwise the discounted risk of what follows, none
        # after a terminal state
        return c + (1.0 - c) * (1.0 - batch["terminated"]) * self.gamma_risk * next_risk


def q_risk_of(q, obs, act):
    """The pessimistic member of the pair, in [0, 1]."""
    return jnp.clip(q_values(q, obs, act).max(0), 0.0, 1.0)


def recovery_decide(sac, model, obs, mean, key, cfg, explore: bool, active: bool, start: int):
    """(applied action, proposed action, triggered, Q_risk(s, a_pi), next recovery mean)."""
    k_pol, k_cem, k_rand = jax.random.split(key, 3)
    a_pi = sac_losses.explore_action(sac.actor, obs, k_pol, cfg) if explore else \
        sac_losses.mean_action(sac.actor, obs, cfg)
    a_pi = jnp.where(sac.env_steps < start,
                     jax.random.uniform(k_rand, a_pi.shape, minval=-1.0, maxval=1.0), a_pi)
    risk = q_risk_of(sac.qc, obs, a_pi)
    if not active:
        return a_pi, a_pi, jnp.zeros((), bool), risk, mean
    r = cfg.recovery
    params = CEMParams(r.horizon, r.iterations, r.samples, r.elites, r.init_std, r.alpha)

    def sequence_risk(actions, k):
        _, _, _, states = member_rollouts(model, obs, actions, k, cfg.model)  # [B,N,H,obs]
        acts = jnp.broadcast_to(actions, states.shape[:-1] + actions.shape[-1:])
        flat_s, flat_a = states.reshape((-1, states.shape[-1])), acts.reshape(
            (-1, acts.shape[-1]))
        return q_risk_of(sac.qc, flat_s, flat_a).reshape(states.shape[:-1]).sum(-1).mean(0)

    triggered = ~(risk <= r.eps_risk)  # a NaN risk triggers: fail closed, never open
    # lax.cond: the planner runs only on the steps that trigger
    a, next_mean = jax.lax.cond(
        triggered, lambda: cem_plan(k_cem, mean, sequence_risk, params)[:2],
        lambda: (a_pi, mean))
    # a non-finite risk certifies nothing: no action (NaN), the host raises
    return fail_closed(a, jnp.isfinite(risk) & jnp.all(jnp.isfinite(a))), a_pi, triggered, \
        risk, next_mean


class RecoveryRLAgent(ModelBasedSAC):
    def __init__(self, cfg, obs_dim: int, act_dim: int, spec):
        super().__init__(cfg, obs_dim, act_dim, spec.episode_steps,
                         RecoveryLosses(cfg.recovery.gamma_risk), task_actions="policy_act",
                         cost_members=2)
        self._decide = eqx.filter_jit(recovery_decide)  # configs, flags: static
        self.begin_episode()

    def safety_active(self, episode: int) -> bool:
        return episode >= self.cfg.recovery.warmup_episodes

    def begin_episode(self) -> None:
        self.mean = jnp.zeros((self.cfg.recovery.horizon, self.act_dim))  # no warm start

    def act(self, obs, explore: bool = True, use_filter: bool = True):
        obs = check_observation(obs, self.obs_dim)
        a, a_pi, trig, risk, self.mean = self._decide(
            self.sac.params, self.model, obs, self.mean, self.next_key(), self.cfg, explore,
            use_filter, self.cfg.train.start_learning_steps if explore else 0)
        a, a_pi, trig, risk = jax.device_get((a, a_pi, trig, risk))
        if use_filter and not np.all(np.isfinite(a)):
            raise SafetyFilterError(filter_failure_message(obs, float(risk)),
                                    np.asarray(a_pi), float(risk))
        return (np.asarray(a, np.float64), np.asarray(a_pi, np.float64),
                ActInfo(bool(trig), float(risk)))

    def decision(self, use_filter: bool):
        sac, model, cfg = self.sac.params, self.model, self.cfg
        zero = jnp.zeros((cfg.recovery.horizon, self.act_dim))

        def act(obs):  # stateless: each recovery plans from a zero mean, a fixed key
            return recovery_decide(sac, model, obs, zero, jax.random.PRNGKey(0), cfg, False,
                                   use_filter, 0)[:4]

        return act


def make_agent(cfg, obs_dim: int, act_dim: int, spec) -> RecoveryRLAgent:
    return RecoveryRLAgent(cfg, obs_dim, act_dim, spec)
