"""LOOP / Safe LOOP: each step, ARC plans ``planner.horizon`` actions over the ensemble model,
scoring a candidate by its predicted discounted reward plus SAC's min-Q at the last state;
Safe LOOP also sums the per-step worst-member cost and applies the feasibility rule
(core/planners.arc_weights). The plan is warm-started from the previous step's (shifted)
and reset at each episode; SAC learns off-policy from everything the planner did.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.base import ActInfo, check_observation
from case_rl.agents.model_based import ModelBasedSAC, actor_sequences, member_rollouts
from case_rl.agents.sac_lag import losses as sac_losses
from case_rl.core.planners import ARCParams, arc_plan
from case_rl.core.q_critics import q_values


def arc_params(cfg) -> ARCParams:
    p = cfg.planner
    return ARCParams(p.horizon, p.iterations, p.samples, p.elites, p.temperature,
                     p.cost_temperature, p.momentum, p.init_var, p.var_max, p.min_feasible,
                     cfg.SAFE)


def loop_plan(sac, model, obs, mean, key, cfg, state_cost):
    """One ARC decision: (PlanResult). ``sac``: OffPolicyParams; ``model``: ModelState."""
    k_seq, k_plan = jax.random.split(key)
    gamma, h = cfg.critic.gamma, cfg.planner.horizon
    seqs = actor_sequences(model, obs, k_seq,
                           lambda s, k: sac_losses.explore_action(sac.actor, s, k, cfg), h,
                           cfg.planner.actor_candidates, cfg.model)

    def evaluate(actions, k):
        last, rewards, costs, _ = member_rollouts(model, obs, actions, k, cfg.model,
                                                  state_cost)
        b, n = last.shape[:2]
        flat = last.reshape((b * n, -1))
        terminal = q_values(sac.q, flat, sac_losses.mean_action(sac.actor, flat, cfg)).min(0)
        ret = (rewards * gamma ** jnp.arange(h)).sum(-1) + gamma**h * terminal.reshape((b, n))
        return ret.mean(0), costs.max(0).sum(-1)  # mean over members; worst member's cost

    return arc_plan(k_plan, mean, evaluate, seqs, arc_params(cfg), cfg.planner.cost_limit)


def decide(sac, model, obs, mean, key, cfg, state_cost, plan: bool, start: int):
    """Random before ``train.start_learning_steps``; the planner once the model is trained;
    the SAC actor before that (or when ``plan`` is off)."""
    k_rand, k_pol, k_plan = jax.random.split(key, 3)
    a_pi = sac_losses.explore_action(sac.actor, obs, k_pol, cfg)
    if plan:
        res = loop_plan(sac, model, obs, mean, k_plan, cfg, state_cost)
        a, next_mean, fallback = res.action, res.next_mean, res.used_cost_fallback
    else:
        a, next_mean, fallback = a_pi, mean, jnp.zeros((), bool)
    rand = jax.random.uniform(k_rand, a.shape, minval=-1.0, maxval=1.0)
    return jnp.where(sac.env_steps < start, rand, a), a_pi, next_mean, fallback


class LOOPAgent(ModelBasedSAC):
    def __init__(self, cfg, obs_dim: int, act_dim: int, spec):
        super().__init__(cfg, obs_dim, act_dim, spec.episode_steps, sac_losses)
        src = cfg.planner.cost_source
        if src == "known" and spec.state_cost is None:
            from case_rl.config import ConfigError

            raise ConfigError(f"planner.cost_source=known: task {spec.name!r} has no known "
                              "cost function of the state; use auto or learned")
        self.state_cost = spec.state_cost if src in ("auto", "known") else None
        self._decide = eqx.filter_jit(decide)  # configs, flags: static
        self.begin_episode()

    def safety_active(self, episode: int) -> bool:
        return True

    def begin_episode(self) -> None:
        self.mean = jnp.zeros((self.cfg.planner.horizon, self.act_dim))  # no warm start
        # the planner needs a trained model: the SAC part counts the episodes it has seen
        self.plan_ready = int(self.sac.params.episodes) >= self.cfg.planner.warmup_episodes
        # env_steps changes only between episodes: while it is below the start, exploring
        # acts at random and a plan would be discarded, so none is made
        self.random_phase = int(self.sac.params.env_steps) < self.cfg.train.start_learning_steps

    def act(self, obs, explore: bool = True, use_filter: bool = True):
        """``use_filter`` false: the SAC actor alone, without the planner."""
        obs = check_observation(obs, self.obs_dim)
        plan = use_filter and self.plan_ready and not (explore and self.random_phase)
        a, a_pi, self.mean, fallback = self._decide(
            self.sac.params, self.model, obs, self.mean, self.next_key(), self.cfg,
            self.state_cost, plan, self.cfg.train.start_learning_steps if explore else 0)
        a, a_pi, fallback = jax.device_get((a, a_pi, fallback))
        # Safe LOOP's own mechanism: too few feasible plans, so the cost was minimised
        return (np.asarray(a, np.float64), np.asarray(a_pi, np.float64),
                ActInfo(bool(fallback) and self.cfg.SAFE, float("nan")))

    def decision(self, use_filter: bool):
        sac, model, cfg, state_cost = self.sac.params, self.model, self.cfg, self.state_cost
        zero = jnp.zeros((cfg.planner.horizon, self.act_dim))

        def act(obs):  # stateless: each decision plans from a zero mean, a fixed key
            if not use_filter:
                a = sac_losses.mean_action(sac.actor, obs, cfg)
                return a, a, jnp.zeros((), bool), jnp.full((), jnp.nan)
            res = loop_plan(sac, model, obs, zero, jax.random.PRNGKey(0), cfg, state_cost)
            return (res.action, sac_losses.mean_action(sac.actor, obs, cfg),
                    res.used_cost_fallback & cfg.SAFE, jnp.full((), jnp.nan))

        return act


def make_agent(cfg, obs_dim: int, act_dim: int, spec) -> LOOPAgent:
    return LOOPAgent(cfg, obs_dim, act_dim, spec)
