"""PETS-style probabilistic ensemble transition model (appendix B).

Member i maps a normalised (s, a) to a diagonal Gaussian over the normalised state
delta, a Gaussian reward, and Bernoulli logits for the constraint cost I and the
termination flag d of the transition. Trained by negative log-likelihood, each member
on its own bootstrap of the replay data (Poisson(1) weights per transition, drawn once
when the transition enters the buffer: the online bootstrap of Oza and Russell).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from case_rl.config import ModelConfig
from case_rl.models.networks import apply_ensemble, apply_mlp, make_ensemble


class ModelStats(NamedTuple):
    """Input/output normalisation fitted on the replay data (not trained by SGD)."""

    in_mean: jnp.ndarray
    in_std: jnp.ndarray
    delta_mean: jnp.ndarray
    delta_std: jnp.ndarray
    reward_mean: jnp.ndarray
    reward_std: jnp.ndarray


class Prediction(NamedTuple):
    next_mean: jnp.ndarray  # next-state mean, raw units
    next_std: jnp.ndarray  # next-state std, raw units
    reward_mean: jnp.ndarray
    reward_std: jnp.ndarray
    cost_logit: jnp.ndarray
    term_logit: jnp.ndarray


def normalise_obs(stats: ModelStats, obs: jnp.ndarray) -> jnp.ndarray:
    """Observation standardised with the model's fitted input statistics (its first
    ``obs_dim`` entries): the critics' and the policy's inputs when they normalise."""
    d = obs.shape[-1]
    return (obs - stats.in_mean[:d]) / stats.in_std[:d]


def identity_stats(obs_dim: int, act_dim: int) -> ModelStats:
    d = obs_dim + act_dim
    return ModelStats(jnp.zeros(d), jnp.ones(d), jnp.zeros(obs_dim), jnp.ones(obs_dim),
                      jnp.zeros(()), jnp.ones(()))


def fit_stats(obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray,
              reward: np.ndarray) -> ModelStats:
    x = np.concatenate([obs, act], axis=-1)
    delta = next_obs - obs
    eps = 1e-6
    return ModelStats(
        jnp.asarray(x.mean(0), jnp.float32), jnp.asarray(x.std(0) + eps, jnp.float32),
        jnp.asarray(delta.mean(0), jnp.float32), jnp.asarray(delta.std(0) + eps, jnp.float32),
        jnp.asarray(reward.mean(), jnp.float32), jnp.asarray(reward.std() + eps, jnp.float32))


class MemberNets(eqx.Module):
    """A member's dynamics network (Gaussian delta and reward) and its own classifier
    for the Bernoulli heads (cost logit, termination logit), stacked over members."""

    dynamics: eqx.nn.MLP
    classifier: eqx.nn.MLP


def init_model(key, obs_dim: int, act_dim: int, cfg: ModelConfig):
    """Raw outputs, in this order: delta mean, delta logvar, reward mean, reward logvar,
    cost logit, term logit. With ``classifier_layers`` 0 one MLP gives all of them;
    otherwise the two logits come from a separate MLP (``MemberNets``), which reads (s, a)
    or, with ``classifier_input=next_state``, the next state alone."""
    n_in = obs_dim + act_dim
    if cfg.classifier_layers == 0:
        return make_ensemble(key, cfg.ensemble_size, n_in, 2 * obs_dim + 4,
                             cfg.hidden_units, cfg.hidden_layers, cfg.activation)
    k_dyn, k_cls = jax.random.split(key)
    n_cls = obs_dim if cfg.classifier_input == "next_state" else n_in
    return MemberNets(
        make_ensemble(k_dyn, cfg.ensemble_size, n_in, 2 * obs_dim + 2, cfg.hidden_units,
                      cfg.hidden_layers, cfg.activation),
        make_ensemble(k_cls, cfg.ensemble_size, n_cls, 2, cfg.hidden_units,
                      cfg.classifier_layers, cfg.activation))


def _raw(net, x, apply, next_obs_n=None):
    """The raw output vector of one member (``apply=apply_mlp``) or of the stack
    (``apply=apply_ensemble``), whichever layout ``net`` has. ``next_obs_n``: the
    normalised next state a ``next_state`` classifier reads (None: it reads ``x``)."""
    if isinstance(net, MemberNets):
        dyn = apply(net.dynamics, x)
        return jnp.concatenate([dyn, apply(net.classifier, x if next_obs_n is None
                                           else next_obs_n)], -1)
    return apply(net, x)


def _reads_next_state(net, cfg: ModelConfig) -> bool:
    return isinstance(net, MemberNets) and cfg.classifier_input == "next_state"


def _bounded_logvar(raw, cfg: ModelConfig):
    # PETS soft bounds: smooth, keeps gradients, never outside [min, max].
    logvar = cfg.max_logvar - jax.nn.softplus(cfg.max_logvar - raw)
    return cfg.min_logvar + jax.nn.softplus(logvar - cfg.min_logvar)


def _split(raw, obs_dim: int, cfg: ModelConfig):
    mu = raw[..., :obs_dim]
    logvar = _bounded_logvar(raw[..., obs_dim:2 * obs_dim], cfg)
    r_mu = raw[..., 2 * obs_dim]
    r_logvar = _bounded_logvar(raw[..., 2 * obs_dim + 1], cfg)
    return mu, logvar, r_mu, r_logvar, raw[..., 2 * obs_dim + 2], raw[..., 2 * obs_dim + 3]


def predict_member(net_i, stats: ModelStats, obs, act, cfg: ModelConfig) -> Prediction:
    """One member's prediction for a batch of (obs, act) in raw units. A ``next_state``
    classifier reads the predicted next-state mean."""
    obs_dim = obs.shape[-1]
    x = (jnp.concatenate([obs, act], -1) - stats.in_mean) / stats.in_std
    if _reads_next_state(net_i, cfg):
        dyn = apply_mlp(net_i.dynamics, x)
        next_mean = obs + stats.delta_mean + stats.delta_std * dyn[..., :obs_dim]
        raw = jnp.concatenate(
            [dyn, apply_mlp(net_i.classifier, normalise_obs(stats, next_mean))], -1)
    else:
        raw = _raw(net_i, x, apply_mlp)
    mu, logvar, r_mu, r_logvar, c_logit, d_logit = _split(raw, obs_dim, cfg)
    return Prediction(
        next_mean=obs + stats.delta_mean + stats.delta_std * mu,
        next_std=stats.delta_std * jnp.exp(0.5 * logvar),
        reward_mean=stats.reward_mean + stats.reward_std * r_mu,
        reward_std=stats.reward_std * jnp.exp(0.5 * r_logvar),
        cost_logit=c_logit, term_logit=d_logit)


def predict_next_mean(net_i, stats: ModelStats, obs, act, cfg: ModelConfig) -> jnp.ndarray:
    """``predict_member(...).next_mean`` without running the classifier: the filter's
    dynamics, which read nothing else."""
    net = net_i.dynamics if isinstance(net_i, MemberNets) else net_i
    x = (jnp.concatenate([obs, act], -1) - stats.in_mean) / stats.in_std
    return obs + stats.delta_mean + stats.delta_std * apply_mlp(net, x)[..., :obs.shape[-1]]


def gaussian_nll(x, mu, logvar):
    return 0.5 * (jnp.square(x - mu) * jnp.exp(-logvar) + logvar + jnp.log(2 * jnp.pi))


def beta_gaussian_nll(x, mu, logvar, beta: float):
    """beta-NLL (Seitzer et al., 2022): the NLL times variance**beta, no gradient through
    that weight. The mean's gradient is (mu - x) / var**(1 - beta): beta = 1 is squared
    error's, beta = 0 the plain NLL's, which moves the mean least where the variance is
    largest."""
    return gaussian_nll(x, mu, logvar) * jax.lax.stop_gradient(jnp.exp(beta * logvar))


def _sample_nlls(net, stats: ModelStats, batch: dict, cfg: ModelConfig, beta: float = 0.0):
    """Each row's NLL under its member, [B, n], from one forward pass: (the loss, plain);
    ``batch`` arrays have the ensemble axis first. ``beta`` > 0: the loss's Gaussian terms
    are the beta-NLL (Seitzer et al., 2022), each weighted by its own variance**beta with
    no gradient through the weight (``model.nll_beta``); the plain NLL is what is logged
    and early-stopped on. At beta 0 the two are the same array."""
    obs_dim = batch["obs"].shape[-1]
    x = (jnp.concatenate([batch["obs"], batch["act"]], -1) - stats.in_mean) / stats.in_std
    # a next_state classifier learns I and d from the true next state
    nxt = normalise_obs(stats, batch["next_obs"]) if _reads_next_state(net, cfg) else None
    raw = _raw(net, x, apply_ensemble, nxt)
    mu, logvar, r_mu, r_logvar, c_logit, d_logit = _split(raw, obs_dim, cfg)
    delta_n = (batch["next_obs"] - batch["obs"] - stats.delta_mean) / stats.delta_std
    reward_n = (batch["reward"] - stats.reward_mean) / stats.reward_std
    bernoulli = (optax.sigmoid_binary_cross_entropy(c_logit, batch["cost"])
                 + optax.sigmoid_binary_cross_entropy(d_logit, batch["terminated"]))
    plain = (gaussian_nll(delta_n, mu, logvar).sum(-1)
             + gaussian_nll(reward_n, r_mu, r_logvar) + bernoulli)
    if beta == 0:
        return plain, plain
    # plain NLL lets the rows it fits worst (largest learned variance) barely move the
    # mean, Ant's extreme actions among them (docs/configuration.md, model.nll_beta)
    loss = (beta_gaussian_nll(delta_n, mu, logvar, beta).sum(-1)
            + beta_gaussian_nll(reward_n, r_mu, r_logvar, beta) + bernoulli)
    return loss, plain


def _sample_nll(net, stats: ModelStats, batch: dict, cfg: ModelConfig):
    """Each row's plain NLL, [B, n]."""
    return _sample_nlls(net, stats, batch, cfg)[1]


def _weighted_mean(nll, weights):
    return jnp.sum(weights * nll) / jnp.maximum(jnp.sum(weights), 1.0)


def model_nll(net, stats: ModelStats, batch: dict, weights, cfg: ModelConfig):
    """Bootstrap-weighted mean NLL; ``batch`` arrays have the ensemble axis first."""
    return _weighted_mean(_sample_nll(net, stats, batch, cfg), weights)


def member_nll(net, stats: ModelStats, batch: dict, weights, cfg: ModelConfig):
    """Each member's weighted mean NLL on its own rows, [B] (a member with no weight: 0)."""
    nll = _sample_nll(net, stats, batch, cfg)
    return jnp.sum(weights * nll, -1) / jnp.maximum(jnp.sum(weights, -1), 1e-8)


def open_loop_loss(net, stats: ModelStats, windows, cfg: ModelConfig):
    """The multi-step term of ``model.rollout_horizon`` K: each member's mean prediction
    rolled K steps open loop from a real state with the real actions, its squared error
    to the real states in units of the delta's std, summed over state dimensions (as the
    NLL), averaged over the window's steps in one episode (``mask``) and the windows, and
    summed over members. ``windows``: (s0 [B, n, obs], actions [B, n, K, act], next
    states [B, n, K, obs], mask [B, n, K])."""
    s0, acts, targets, mask = windows

    def member_error(net_i, s0, acts, targets, mask):
        def step(s, xs):
            a, m = xs
            # a window that left its episode holds its state: no extra step to overflow
            s_next = jnp.where(m[:, None] > 0, predict_next_mean(net_i, stats, s, a, cfg), s)
            return s_next, s_next

        pred = jax.lax.scan(step, s0, (jnp.swapaxes(acts, 0, 1), mask.T))[1]  # [K, n, obs]
        err = jnp.sum(jnp.square((pred - jnp.swapaxes(targets, 0, 1)) / stats.delta_std), -1)
        m = mask.T
        return jnp.sum(m * err) / jnp.maximum(jnp.sum(m), 1.0)

    errors = eqx.filter_vmap(member_error, in_axes=(eqx.if_array(0), 0, 0, 0, 0))(
        net, s0, acts, targets, mask)
    return jnp.sum(errors)


def model_loss(net, stats: ModelStats, batch: dict, weights, cfg: ModelConfig, windows=None):
    """(the loss, its NLL part): the NLL (beta-NLL with ``model.nll_beta`` > 0), plus the
    open-loop term when ``windows`` are given (rollout_horizon > 1). The NLL part, plain
    at every beta and horizon, is what the logs' ``model_nll`` reports."""
    loss_rows, plain_rows = _sample_nlls(net, stats, batch, cfg, cfg.nll_beta)
    loss = _weighted_mean(loss_rows, weights)
    nll = loss if cfg.nll_beta == 0 else jax.lax.stop_gradient(
        _weighted_mean(plain_rows, weights))
    return (loss if windows is None else loss + open_loop_loss(net, stats, windows, cfg)), nll


def make_model_optimizer(cfg: ModelConfig):
    return optax.adamw(cfg.learning_rate, weight_decay=cfg.weight_decay)


def model_train(net, opt_state, stats: ModelStats, batches: dict, weights, cfg: ModelConfig,
                windows=None):
    """``U`` gradient steps over stacked minibatches ``batches[k]: [U, B, batch, ...]`` of
    the NLL, plus the open-loop term on ``windows`` (each array [U, B, ...]) if given.
    Returns the trained net, the optimiser state and each step's NLL."""
    opt = make_model_optimizer(cfg)
    params, static = eqx.partition(net, eqx.is_array)

    def step(carry, xs):
        params, opt_state = carry
        batch, w, win = xs
        (_, nll), grads = jax.value_and_grad(
            lambda p: model_loss(eqx.combine(p, static), stats, batch, w, cfg, win),
            has_aux=True)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), nll

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state),
                                              (batches, weights, windows))
    return eqx.combine(params, static), opt_state, losses
