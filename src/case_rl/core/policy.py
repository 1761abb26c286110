"""Tanh-Gaussian policy pi_theta (Table 3: 2 x 256 ReLU); SAC's actor is the same kind."""

from __future__ import annotations

from typing import Protocol

import equinox as eqx
import jax
import jax.numpy as jnp

from case_rl.models.dynamics import normalise_obs
from case_rl.models.networks import apply_mlp, make_mlp


class ActorConfig(Protocol):
    """What the policy reads from an algorithm's actor section."""

    hidden_layers: int
    hidden_units: int
    activation: str
    min_log_std: float
    max_log_std: float
    normalize_inputs: bool


def init_policy(key, obs_dim: int, act_dim: int, cfg: ActorConfig) -> eqx.nn.MLP:
    mlp = make_mlp(key, obs_dim, 2 * act_dim, cfg.hidden_units, cfg.hidden_layers,
                   cfg.activation)
    # small last layer: the first episodes explore around a = 0 (the middle of the box,
    # hover thrust on quad2d) instead of a random state-dependent bias
    last = mlp.layers[-1]
    return eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), mlp,
                       (last.weight * 0.01, jnp.zeros_like(last.bias)))


def policy_mean_logstd(policy, obs, cfg: ActorConfig, stats):
    """The tanh-Gaussian's pre-tanh mean mu and its log-std, bounded smoothly."""
    out = apply_mlp(policy, normalise_obs(stats, obs) if cfg.normalize_inputs else obs)
    act_dim = out.shape[-1] // 2
    mu, raw = out[..., :act_dim], out[..., act_dim:]
    # smooth squash of log-std into [min, max]
    log_std = cfg.min_log_std + 0.5 * (cfg.max_log_std - cfg.min_log_std) * (jnp.tanh(raw) + 1)
    return mu, log_std


def policy_pre_tanh_mean(policy, obs, cfg: ActorConfig, stats):
    """mu before the tanh squash: the divergence checks read its size (core/checks.py)."""
    return policy_mean_logstd(policy, obs, cfg, stats)[0]


def policy_mean_action(policy, obs, cfg: ActorConfig, stats):
    """Deterministic action tanh(mu): used in the filter's rollouts and at evaluation.
    ``stats`` (ModelStats) standardise the input when ``cfg.normalize_inputs``."""
    mu, _ = policy_mean_logstd(policy, obs, cfg, stats)
    return jnp.tanh(mu)


def policy_sample(policy, obs, key, cfg: ActorConfig, stats):
    """Reparameterised sample in [-1, 1] and its log-probability."""
    mu, log_std = policy_mean_logstd(policy, obs, cfg, stats)
    eps = jax.random.normal(key, mu.shape)
    pre = mu + jnp.exp(log_std) * eps
    action = jnp.tanh(pre)
    logp = (-0.5 * eps**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
    logp = logp - (2 * (jnp.log(2.0) - pre - jax.nn.softplus(-2 * pre))).sum(-1)
    return action, logp
