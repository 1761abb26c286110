"""The model phase's early stop (model.early_stopping_patience): each member is scored on
the rows its own bootstrap left out, and keeps its best snapshot."""

import equinox as eqx
import jax
import numpy as np
import pytest

from case_rl.config import ConfigError, ModelConfig
from case_rl.data.replay import ReplayBuffer
from case_rl.models.dynamics import init_model, make_model_optimizer, member_nll
from case_rl.models.training import MODEL_CHUNK, keep_improved, train_model_phase

A = np.array([[1.0, 0.1], [-0.2, 0.9]])


def _buffer(n=600, members=3, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    nxt = (s @ A.T + 0.5 * a @ np.array([[0.0, 1.0]]) +
           0.05 * rng.standard_normal((n, 2))).astype(np.float32)
    buf = ReplayBuffer(2 * n, 2, 1, members, np.random.default_rng(seed + 1))
    buf.add_episode({"obs": s, "act": a, "next_obs": nxt, "reward": s[:, 0],
                     "cost": (s[:, 0] > 0.5).astype(np.float32),
                     "obs_cost": np.zeros(n, np.float32),
                     "terminated": np.zeros(n, np.float32)})
    return buf


def _leaves(net):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(eqx.filter(net, eqx.is_array))]


def test_out_of_bag_rows_are_those_the_member_never_trains_on():
    buf = _buffer()
    batch, mask, counts = buf.out_of_bag(3, 128)
    boot = buf.boot[: buf.size]
    for i in range(3):
        assert counts[i] == int((boot[:, i] == 0).sum()) > 128  # ~37 % of 600
        assert mask[i].sum() == 128
        # every held-out row of member i has bootstrap weight 0 for member i
        rows = [np.flatnonzero((buf.data["obs"][: buf.size] == o).all(1))[0]
                for o in batch["obs"][i]]
        assert np.all(boot[rows, i] == 0)
    # fewer such rows than asked: the rest is padding with mask 0
    _, mask, counts = buf.out_of_bag(3, 1000)
    np.testing.assert_array_equal(mask.sum(1), counts)


def test_keep_improved_takes_each_member_from_its_own_side():
    cfg = ModelConfig(ensemble_size=3, hidden_layers=1, hidden_units=8)
    old, new = init_model(jax.random.PRNGKey(0), 2, 1, cfg), init_model(
        jax.random.PRNGKey(1), 2, 1, cfg)
    mixed = keep_improved(old, new, np.array([True, False, True]))
    for m, o, n in zip(_leaves(mixed), _leaves(old), _leaves(new)):
        np.testing.assert_array_equal(m[0], n[0])
        np.testing.assert_array_equal(m[1], o[1])
        np.testing.assert_array_equal(m[2], n[2])


def _phase(lr, patience, rate=5.0):
    buf = _buffer()
    cfg = ModelConfig(ensemble_size=3, hidden_layers=2, hidden_units=32, batch_size=64,
                      learning_rate=lr, updates_per_step=rate,
                      early_stopping_patience=patience)
    net = init_model(jax.random.PRNGKey(0), 2, 1, cfg)
    opt = make_model_optimizer(cfg).init(eqx.filter(net, eqx.is_array))
    out = train_model_phase(net, opt, buf, cfg, buf.size)
    return buf, cfg, net, out


def _held_out_nll(buf, cfg, net, stats):
    batch, mask, _ = buf.out_of_bag(cfg.ensemble_size, 10_000)
    return np.asarray(member_nll(net, stats, batch, mask, cfg))


def test_a_phase_that_only_hurts_the_held_out_rows_returns_the_start():
    # a learning rate this large makes every step worse on held-out rows: after
    # `patience` chunks without a gain the phase stops and keeps the start, per member
    buf, cfg, start, (net, stats, _, _, steps) = _phase(lr=5.0, patience=2)
    assert steps == 2 * MODEL_CHUNK < 5 * buf.size  # stopped long before the cap
    for a, b in zip(_leaves(net), _leaves(start)):
        np.testing.assert_array_equal(a, b)


def test_a_learnable_system_trains_and_the_held_out_nll_falls():
    buf, cfg, start, (net, stats, _, _, steps) = _phase(lr=3e-3, patience=2)
    assert steps >= 4 * MODEL_CHUNK
    before, after = _held_out_nll(buf, cfg, start, stats), _held_out_nll(buf, cfg, net, stats)
    assert np.all(after < before - 1.0)
    # no early stop: every owed step runs (5 per env step, whole chunks)
    _, _, _, (_, _, _, _, all_steps) = _phase(lr=3e-3, patience=None)
    assert all_steps == 5 * buf.size // MODEL_CHUNK * MODEL_CHUNK


def test_patience_below_one_is_refused():
    with pytest.raises(ConfigError, match="early_stopping_patience"):
        ModelConfig(early_stopping_patience=0).validate()
