"""What the model-based baselines (LOOP / Safe LOOP, model-based Recovery RL) share: the
ensemble model's training phase and rollouts of candidate action sequences through it.

The model is CASE's probabilistic ensemble (``models/dynamics.py``): the same NLL, the
same bootstrap weights, the same normaliser, so differences between the methods are in
how they use it, not in the model.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from case_rl.config import ModelConfig
from case_rl.models.dynamics import predict_member
from case_rl.models.training import train_model_phase


class ModelState(eqx.Module):
    net: eqx.nn.MLP  # stacked ensemble
    stats: tuple  # ModelStats


def member_rollouts(model: ModelState, obs, actions, key, cfg: ModelConfig, state_cost=None):
    """Every member rolls every candidate out from ``obs`` (one sampled trajectory per
    member: PETS' TS-infinity with one particle per member).

    ``actions``: [N, H, A]. Returns (last states [B, N, obs], rewards [B, N, H],
    costs [B, N, H], states [B, N, H, obs] at which each action is applied); a cost is the
    task's I(s') when ``state_cost`` is given, else the cost head's P(I(s') = 1)."""
    b = cfg.ensemble_size
    n = actions.shape[0]
    s0 = jnp.broadcast_to(obs, (b, n) + obs.shape)

    def step(states, xs):
        a_t, k = xs
        noise = jax.random.normal(k, states.shape)

        def one(net_i, s_i, z_i):
            pred = predict_member(net_i, model.stats, s_i, a_t, cfg)
            nxt = pred.next_mean + pred.next_std * z_i
            c = state_cost(nxt) if state_cost is not None else jax.nn.sigmoid(
                pred.cost_logit)
            return nxt, pred.reward_mean, c

        nxt, r, c = eqx.filter_vmap(one)(model.net, states, noise)
        return nxt, (r, c, states)

    keys = jax.random.split(key, actions.shape[1])
    last, (rewards, costs, states) = jax.lax.scan(step, s0,
                                                  (jnp.swapaxes(actions, 0, 1), keys))
    return (last, jnp.moveaxis(rewards, 0, -1), jnp.moveaxis(costs, 0, -1),
            jnp.moveaxis(states, 0, 2))


def actor_sequences(model: ModelState, obs, key, sample_action, horizon: int, count: int,
                    cfg: ModelConfig):
    """``count`` action sequences [count, H, A] the policy proposes along the model's mean
    prediction (member k mod B for sequence k): LOOP's actor-guided candidates."""
    members = jnp.arange(count) % cfg.ensemble_size
    arrays, static = eqx.partition(model.net, eqx.is_array)

    def one(m, k):
        net = eqx.combine(jax.tree_util.tree_map(lambda x: x[m], arrays), static)

        def step(s, kt):
            a = sample_action(s, kt)
            return predict_member(net, model.stats, s, a, cfg).next_mean, a

        _, acts = jax.lax.scan(step, obs, jax.random.split(k, horizon))
        return acts

    return jax.vmap(one)(members, jax.random.split(key, count))


class ModelBasedSAC:
    """The state both model-based baselines hold: a SAC learner (the shared off-policy
    agent with lambda fixed at 0: plain SAC) and the ensemble model. ``params``,
    ``opt_states`` and ``key`` gather both, for checkpoints."""

    def __init__(self, cfg, obs_dim: int, act_dim: int, episode_steps: int, losses,
                 task_actions: str = "act", cost_members: int = 1):
        from case_rl.agents.offpolicy import OffPolicyAgent
        from case_rl.agents.offpolicy_config import LagrangeConfig
        from case_rl.agents.sac_lag.config import SACLagConfig
        from case_rl.models.dynamics import identity_stats, init_model, make_model_optimizer

        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        k_sac, k_model = jax.random.split(jax.random.PRNGKey(cfg.train.seed))
        # a multiplier that never moves from 0: the SAC loss without a cost term
        sac_cfg = SACLagConfig(actor=cfg.actor, critic=cfg.critic, train=cfg.train,
                               lagrange=LagrangeConfig(multiplier_init=0.0,
                                                       warmup_steps=2**31 - 1))
        self.sac = OffPolicyAgent(sac_cfg, obs_dim, act_dim, episode_steps, losses,
                                  task_actions, key=k_sac, cost_members=cost_members)
        self.model = ModelState(init_model(k_model, obs_dim, act_dim, cfg.model),
                                identity_stats(obs_dim, act_dim))
        self.model_opt = make_model_optimizer(cfg.model).init(
            eqx.filter(self.model.net, eqx.is_array))
        self.episodes_trained = 0

    buffer_members = property(lambda self: self.cfg.model.ensemble_size)

    @property
    def params(self):
        return (self.sac.params, self.model)

    @params.setter
    def params(self, value):
        self.sac.params, self.model = value

    @property
    def opt_states(self):
        return (self.sac.opt_states, self.model_opt)

    @opt_states.setter
    def opt_states(self, value):
        self.sac.opt_states, self.model_opt = value

    @property
    def key(self):
        return self.sac.key

    @key.setter
    def key(self, value):
        self.sac.key = value

    def next_key(self):
        self.sac.key, sub = jax.random.split(self.sac.key)
        return sub

    def lagrange_multiplier(self) -> None:
        return None

    def begin_episode(self) -> None:
        pass

    def model_ready(self, episode: int, warmup: int) -> bool:
        return episode >= warmup

    def update(self, buffer, fresh: dict | None = None) -> dict[str, float]:
        import time

        t0 = time.perf_counter()
        new = len(fresh["obs"]) if fresh is not None else buffer.size
        net, stats, self.model_opt, nll, _ = train_model_phase(
            self.model.net, self.model_opt, buffer, self.cfg.model, new)
        self.model = ModelState(net, stats)
        out = {"model_nll": nll, "time_model": time.perf_counter() - t0}
        out.update(self.sac.update(buffer, fresh))
        out.pop("lagrange_multiplier", None)
        return out
