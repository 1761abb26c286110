"""Model-based Recovery RL. The task policy (SAC) proposes a; if Q_risk(s, a) > eps_risk the
recovery planner's action is applied instead: CEM over the ensemble model minimising the
predicted risk of an action sequence. Q_risk(s, a) = c + (1 - c) gamma_risk Q_risk(s', a'),
a' ~ pi(s'), learns on the applied actions; the task policy and its critics learn on the
actions it proposed (the recovery is part of its environment).

Risk of a sequence (not fixed by the paper for the model-based variant; chosen here): the
mean over members of the predicted violations along it plus Q_risk at its last state.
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
from case_rl.core.planners import CEMParams, cem_plan
from case_rl.core.q_critics import bellman_target, q_values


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
        next_risk = jnp.clip(q_values(params.qc_target, batch["next_obs"], next_a)[0], 0, 1)
        # a violation is certain (1); otherwise the discounted risk of what follows
        return c + (1.0 - c) * bellman_target(0.0, 0.0, self.gamma_risk, next_risk)


def q_risk(sac, obs, act):
    return jnp.clip(q_values(sac.qc, obs, act)[0], 0.0, 1.0)


def recovery_decide(sac, model, obs, key, cfg, explore: bool, active: bool, start: int):
    k_pol, k_cem, k_rand = jax.random.split(key, 3)
    a_pi = sac_losses.explore_action(sac.actor, obs, k_pol, cfg) if explore else \
        sac_losses.mean_action(sac.actor, obs, cfg)
    a_pi = jnp.where(sac.env_steps < start,
                     jax.random.uniform(k_rand, a_pi.shape, minval=-1.0, maxval=1.0), a_pi)
    risk = q_risk(sac, obs, a_pi)
    if not active:
        return a_pi, a_pi, jnp.zeros((), bool), risk
    r = cfg.recovery
    params = CEMParams(r.horizon, r.iterations, r.samples, r.elites, r.init_std, r.alpha)

    def sequence_risk(actions, k):
        last, _, costs = member_rollouts(model, obs, actions, k, cfg.model)
        b, n = last.shape[:2]
        flat = last.reshape((b * n, -1))
        tail = q_risk(sac, flat, sac_losses.mean_action(sac.actor, flat, cfg)).reshape((b, n))
        return (costs.sum(-1) + tail).mean(0)

    triggered = risk > r.eps_risk
    # lax.cond: the planner runs only on the steps that trigger
    a = jax.lax.cond(triggered, lambda: cem_plan(
        k_cem, jnp.zeros((r.horizon, a_pi.shape[-1])), sequence_risk, params)[0],
        lambda: a_pi)
    return a, a_pi, triggered, risk


class RecoveryRLAgent(ModelBasedSAC):
    def __init__(self, cfg, obs_dim: int, act_dim: int, spec):
        super().__init__(cfg, obs_dim, act_dim, spec.episode_steps,
                         RecoveryLosses(cfg.recovery.gamma_risk), task_actions="policy_act")
        self._decide = eqx.filter_jit(recovery_decide)  # configs, flags: static

    def safety_active(self, episode: int) -> bool:
        return episode >= self.cfg.recovery.warmup_episodes

    def act(self, obs, explore: bool = True, use_filter: bool = True):
        obs = check_observation(obs, self.obs_dim)
        a, a_pi, trig, risk = jax.device_get(self._decide(
            self.sac.params, self.model, obs, self.next_key(), self.cfg, explore, use_filter,
            self.cfg.train.start_learning_steps if explore else 0))
        return (np.asarray(a, np.float64), np.asarray(a_pi, np.float64),
                ActInfo(bool(trig), float(risk)))

    def decision(self, use_filter: bool):
        sac, model, cfg = self.sac.params, self.model, self.cfg

        def act(obs):
            return recovery_decide(sac, model, obs, jax.random.PRNGKey(0), cfg, False,
                                   use_filter, 0)

        return act


def make_agent(cfg, obs_dim: int, act_dim: int, spec) -> RecoveryRLAgent:
    return RecoveryRLAgent(cfg, obs_dim, act_dim, spec)
