"""The ensemble model learns a known linear-Gaussian system by NLL (appendix B)."""

import equinox as eqx
import jax
import numpy as np
import pytest

from case_rl.config import ModelConfig
from case_rl.models.dynamics import (
    beta_gaussian_nll,
    fit_stats,
    init_model,
    make_model_optimizer,
    model_loss,
    model_nll,
    model_train,
    predict_member,
)
from case_rl.models.networks import member

A = np.array([[1.0, 0.1], [-0.2, 0.9]])
B = np.array([[0.0], [0.5]])
NOISE = 0.05


def _data(rng, n):
    s = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    s_next = s @ A.T + a @ B.T + NOISE * rng.standard_normal((n, 2))
    return {"obs": s, "act": a, "next_obs": s_next.astype(np.float32),
            "reward": (s[:, 0] - a[:, 0]).astype(np.float32),
            "cost": (s[:, 0] > 0.5).astype(np.float32),
            "terminated": np.zeros(n, np.float32)}


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    cfg = ModelConfig(ensemble_size=3, hidden_layers=2, hidden_units=64, batch_size=128,
                      learning_rate=3e-3)
    data = _data(rng, 4000)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    net = init_model(jax.random.PRNGKey(0), 2, 1, cfg)
    opt_state = make_model_optimizer(cfg).init(eqx.filter(net, eqx.is_array))
    updates = 1500
    idx = rng.integers(0, 4000, (updates, 3, 128))
    batches = {k: v[idx] for k, v in data.items()}
    weights = np.ones((updates, 3, 128), np.float32)
    first = {k: v[0] for k, v in batches.items()}
    nll_before = float(model_nll(net, stats, first, weights[0], cfg))
    net, _, losses = model_train(net, opt_state, stats, batches, weights, cfg)
    return cfg, net, stats, nll_before, np.asarray(losses), rng


def test_nll_falls(trained):
    _, _, _, nll_before, losses, _ = trained
    assert losses[-100:].mean() < nll_before - 5.0  # nats per transition
    assert losses[-100:].mean() < losses[:100].mean()


def test_predictions_match_linear_gaussian_system(trained):
    cfg, net, stats, _, _, rng = trained
    test = _data(rng, 500)
    for i in range(cfg.ensemble_size):
        pred = predict_member(member(net, i), stats, test["obs"], test["act"], cfg)
        true_mean = test["obs"] @ A.T + test["act"] @ B.T
        assert np.abs(np.asarray(pred.next_mean) - true_mean).mean() < 0.02
        # the learned aleatoric std recovers the true noise level
        assert np.median(np.asarray(pred.next_std)) == pytest.approx(NOISE, rel=0.3)
        assert np.abs(np.asarray(pred.reward_mean) - test["reward"]).mean() < 0.05
        cost_pred = np.asarray(pred.cost_logit) > 0
        assert (cost_pred == (test["cost"] > 0.5)).mean() > 0.95


def test_beta_nll_gradients_by_hand():
    # x = 1, mu = 0, var = 4: plain NLL's d/dmu = -(x - mu) / var = -0.25; beta-NLL's is
    # var**beta times that: -0.5 at beta 0.5, -1 (squared error's) at beta 1. At beta 1
    # d/dlogvar = var * 0.5 * (1 - (x - mu)**2 / var) = 4 * 0.5 * 0.75 = 1.5
    x, logvar = 1.0, float(np.log(4.0))
    for beta, d_mu in ((0.0, -0.25), (0.5, -0.5), (1.0, -1.0)):
        g = jax.grad(beta_gaussian_nll, argnums=1)(x, 0.0, logvar, beta)
        assert float(g) == pytest.approx(d_mu, rel=1e-5)
    g_lv = jax.grad(beta_gaussian_nll, argnums=2)(x, 0.0, logvar, 1.0)
    assert float(g_lv) == pytest.approx(1.5, rel=1e-5)
    # the value is the NLL times var**beta
    plain = 0.5 * (0.25 + np.log(4.0) + np.log(2 * np.pi))
    assert float(beta_gaussian_nll(x, 0.0, logvar, 1.0)) == pytest.approx(4 * plain, rel=1e-5)


def test_beta_nll_trains_on_beta_and_reports_the_plain_nll():
    data = _data(np.random.default_rng(1), 32)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    batch = {k: np.stack([v, v]) for k, v in data.items()}
    w = np.ones((2, 32), np.float32)
    plain_cfg = ModelConfig(ensemble_size=2, hidden_layers=1, hidden_units=8)
    beta_cfg = ModelConfig(ensemble_size=2, hidden_layers=1, hidden_units=8, nll_beta=1.0)
    net = init_model(jax.random.PRNGKey(0), 2, 1, plain_cfg)
    loss0, nll0 = model_loss(net, stats, batch, w, plain_cfg)
    loss1, nll1 = model_loss(net, stats, batch, w, beta_cfg)
    assert float(loss0) == pytest.approx(float(nll0))
    assert float(nll1) == pytest.approx(float(nll0), rel=1e-6)  # logged: the plain NLL
    assert abs(float(loss1) - float(loss0)) > 1e-3  # trained on: the beta-weighted loss
    with pytest.raises(ValueError, match=r"nll_beta must be in \[0, 1\]"):
        ModelConfig(nll_beta=2.0).validate()


def test_bootstrap_weights_zero_out_a_member():
    data = _data(np.random.default_rng(1), 16)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    batch = {k: np.stack([v, v]) for k, v in data.items()}
    w_both = np.ones((2, 16), np.float32)
    w_first = w_both.copy()
    w_first[1] = 0.0  # member 1 sees none of these transitions
    for layers in (0, 1):  # shared heads, and the dynamics net + its own classifier
        cfg = ModelConfig(ensemble_size=2, hidden_layers=1, hidden_units=8,
                          classifier_layers=layers)
        net = init_model(jax.random.PRNGKey(0), 2, 1, cfg)
        g_first = eqx.filter_grad(lambda n, c=cfg: model_nll(n, stats, batch, w_first, c))(net)
        for net_grad in ((g_first,) if layers == 0 else (g_first.dynamics, g_first.classifier)):
            leaf = np.asarray(net_grad.layers[0].weight)
            assert np.abs(leaf[1]).max() == 0.0 and np.abs(leaf[0]).max() > 0.0


def _slow_cart(rng, n):
    """A slow, almost deterministic system (a cart at dt = 0.01, as rwrl-cartpole): the
    Gaussian NLL's learned variance goes small and its gradients large. The cost is a
    step in the next position, |x'| >= 0.6 (the slider constraint)."""
    x, v, a = (rng.uniform(-lim, lim, (n, 1)) for lim in (1.0, 2.0, 1.0))
    nxt = np.concatenate([x + 0.01 * v, v + 0.1 * a], 1) + 1e-4 * rng.standard_normal((n, 2))
    return {"obs": np.concatenate([x, v], 1).astype(np.float32),
            "act": a.astype(np.float32), "next_obs": nxt.astype(np.float32),
            "reward": np.zeros(n, np.float32),
            "cost": (np.abs(nxt[:, 0]) >= 0.6).astype(np.float32),
            "terminated": np.zeros(n, np.float32)}


def _cost_bce(classifier_layers: int) -> float:
    rng = np.random.default_rng(0)
    cfg = ModelConfig(ensemble_size=2, hidden_layers=2, hidden_units=64, batch_size=128,
                      classifier_layers=classifier_layers)
    data = _slow_cart(rng, 4000)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    net = init_model(jax.random.PRNGKey(0), 2, 1, cfg)
    opt_state = make_model_optimizer(cfg).init(eqx.filter(net, eqx.is_array))
    idx = rng.integers(0, 4000, (600, 2, 128))
    net, _, _ = model_train(net, opt_state, stats, {k: v[idx] for k, v in data.items()},
                            np.ones((600, 2, 128), np.float32), cfg)
    test = _slow_cart(rng, 1000)
    logit = np.asarray(predict_member(member(net, 0), stats, test["obs"], test["act"],
                                      cfg).cost_logit)
    p, c = 1.0 / (1.0 + np.exp(-logit)), test["cost"]
    return float(-np.mean(c * np.log(p + 1e-7) + (1 - c) * np.log(1 - p + 1e-7)))


def test_own_classifier_learns_a_cost_step_the_shared_heads_miss():
    """What rwrl-cartpole showed: with the Bernoulli heads on the dynamics network (the
    paper's layout, the default) the cost head does not learn |x'| >= 0.6 beside
    near-deterministic dynamics (measured BCE 0.67 after 600 steps, worse than the base
    rate's 0.5); with its own classifier (``model.classifier_layers=2``) it does (0.08)."""
    assert _cost_bce(2) < 0.15
    assert _cost_bce(0) > 0.3


@pytest.mark.parametrize("classifier_layers", [0, 2])
def test_next_mean_alone_is_the_full_predictions_next_mean(classifier_layers):
    """The filter's dynamics (``predict_next_mean``, which skips the classifier) are the
    model's next-state mean, in both layouts."""
    from case_rl.models.dynamics import predict_next_mean

    cfg = ModelConfig(ensemble_size=2, hidden_layers=2, hidden_units=16,
                      classifier_layers=classifier_layers)
    data = _data(np.random.default_rng(2), 32)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    net = member(init_model(jax.random.PRNGKey(1), 2, 1, cfg), 1)
    full = predict_member(net, stats, data["obs"], data["act"], cfg).next_mean
    alone = predict_next_mean(net, stats, data["obs"], data["act"], cfg)
    np.testing.assert_allclose(np.asarray(alone), np.asarray(full), rtol=1e-6, atol=1e-6)


def _servo(rng, n_safe, n_viol):
    """What rwrl-quadruped's actions are: position targets the joints reach, s' = a;
    cost I(max |s'| > 0.5). Safe data only near the origin (small targets from small
    states), violating data only from far states with far targets."""
    def far(n):
        return rng.uniform(0.6, 1.0, (n, 2)) * rng.choice([-1, 1], (n, 2))
    s = np.concatenate([rng.uniform(-0.3, 0.3, (n_safe, 2)), far(n_viol)]).astype(np.float32)
    a = np.concatenate([rng.uniform(-0.3, 0.3, (n_safe, 2)), far(n_viol)]).astype(np.float32)
    nxt = (a + 0.01 * rng.standard_normal(a.shape)).astype(np.float32)
    n = len(s)
    return {"obs": s, "act": a, "next_obs": nxt, "reward": np.zeros(n, np.float32),
            "cost": (np.abs(nxt).max(-1) > 0.5).astype(np.float32),
            "terminated": np.zeros(n, np.float32)}


def _servo_zero_action_cost(classifier_input: str, seed: int) -> float:
    """Mean P(cost) the model gives zero actions (which reach s' = 0, safe) from the
    violating states, after 2 000 NLL steps on ``_servo`` data."""
    rng = np.random.default_rng(seed)
    cfg = ModelConfig(ensemble_size=2, hidden_layers=2, hidden_units=64, batch_size=128,
                      classifier_layers=2, classifier_input=classifier_input)
    data = _servo(rng, 200, 1800)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    net = init_model(jax.random.PRNGKey(seed), 2, 2, cfg)
    opt_state = make_model_optimizer(cfg).init(eqx.filter(net, eqx.is_array))
    idx = rng.integers(0, len(data["obs"]), (2000, 2, 128))
    net, _, _ = model_train(net, opt_state, stats, {k: v[idx] for k, v in data.items()},
                            np.ones((2000, 2, 128), np.float32), cfg)
    test = _servo(rng, 0, 500)
    pred = predict_member(member(net, 0), stats, test["obs"], np.zeros_like(test["act"]),
                          cfg)
    assert np.abs(np.asarray(pred.next_mean)).max() < 0.2  # the dynamics got s' = a
    return float(np.mean(1.0 / (1.0 + np.exp(-np.asarray(pred.cost_logit)))))


def test_next_state_classifier_calls_a_safe_next_state_safe_from_anywhere():
    """The rwrl-quadruped question (docs/notes/benchmark-tasks.md): is a zero action from a
    violating state safe, when violations were only ever seen from such states? A classifier of
    s' (``model.classifier_input=next_state``) answers from where the action leads: P(cost)
    0.002 and 0.004 on seeds 0 and 1 here. The (s, a) classifier extrapolates, and less
    well: 0.059, 0.029 (0.014 on seed 2). On quadruped it called every action violating
    (docs/notes/benchmark-tasks.md); this toy does not reproduce that, so the test asserts only the
    next-state classifier's answer and that it is clearly below the (s, a) one."""
    next_state = _servo_zero_action_cost("next_state", 0)
    assert next_state < 0.02
    assert next_state < _servo_zero_action_cost("state_action", 0) / 3
    assert _servo_zero_action_cost("next_state", 1) < 0.02


def test_next_state_classifier_reads_the_predicted_next_mean_alone():
    from case_rl.models.dynamics import normalise_obs
    from case_rl.models.networks import apply_mlp

    cfg = ModelConfig(ensemble_size=2, hidden_layers=2, hidden_units=16,
                      classifier_layers=1, classifier_input="next_state")
    data = _data(np.random.default_rng(3), 32)
    stats = fit_stats(data["obs"], data["act"], data["next_obs"], data["reward"])
    net = member(init_model(jax.random.PRNGKey(2), 2, 1, cfg), 0)
    pred = predict_member(net, stats, data["obs"], data["act"], cfg)
    logits = apply_mlp(net.classifier, normalise_obs(stats, pred.next_mean))
    np.testing.assert_allclose(np.asarray(pred.cost_logit), np.asarray(logits[..., 0]),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(pred.term_logit), np.asarray(logits[..., 1]),
                               rtol=1e-5, atol=1e-5)

