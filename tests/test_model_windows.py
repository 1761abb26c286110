"""model.rollout_horizon: the buffer's episode-contiguous windows and the open-loop term
of the model's loss, checked on hand-built buffers and a hand-computed case."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.config import ConfigError, ModelConfig
from case_rl.data.replay import ReplayBuffer
from case_rl.models.dynamics import (
    ModelStats,
    fit_stats,
    init_model,
    make_model_optimizer,
    model_nll,
    model_train,
    open_loop_loss,
    predict_next_mean,
)
from case_rl.models.networks import member


def _episode(first_row: int, n: int) -> dict:
    """Row r's state is (r, r); within the episode s_{t+1} is the next row's s_t."""
    s = np.arange(first_row, first_row + n + 1, dtype=np.float32)[:, None].repeat(2, 1)
    s[-1] += 0.5  # the last next state is not any row's start state
    z = np.zeros(n, np.float32)
    return {"obs": s[:-1], "act": s[:-1, :1] * 10, "next_obs": s[1:], "reward": z,
            "cost": z, "obs_cost": z, "terminated": z}


def _buffer(capacity: int, lengths, seed: int = 0) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, 2, 1, 2, np.random.default_rng(seed))
    row = 0
    for n in lengths:
        buf.add_episode(_episode(row, n))
        row += 100  # a new episode starts far away from the last one's states
    return buf


def _check_windows(buf: ReplayBuffer, horizon: int, expected_len) -> None:
    """Every drawn window reads its own episode's consecutive rows, for as many steps as
    ``expected_len(start state)`` says, and is masked after them."""
    s0, acts, nxt, mask = buf.model_windows(40, 2, 16, horizon)
    assert s0.shape == (40, 2, 16, 2) and acts.shape == (40, 2, 16, horizon, 1)
    assert nxt.shape == (40, 2, 16, horizon, 2) and mask.shape == (40, 2, 16, horizon)
    seen = set()
    for s, a, x, m in zip(s0.reshape(-1, 2), acts.reshape(-1, horizon),
                          nxt.reshape(-1, horizon, 2), mask.reshape(-1, horizon)):
        n = expected_len(float(s[0]))
        seen.add(float(s[0]))
        np.testing.assert_array_equal(m, np.arange(horizon) < n)
        np.testing.assert_array_equal(a[:n], (s[0] + np.arange(n)) * 10)
        np.testing.assert_array_equal(x[:n - 1, 0], s[0] + 1 + np.arange(n - 1))
    assert len(seen) == buf.size  # starts are uniform over every row


def test_windows_stay_inside_their_episode():
    buf = _buffer(50, [3, 5])  # rows 0-2 (states 0-2), rows 3-7 (states 100-104)
    left = {0: 3, 1: 2, 2: 1, 100: 5, 101: 4, 102: 3, 103: 2, 104: 1}
    _check_windows(buf, 4, lambda s: min(4, left[int(s)]))


def test_windows_of_a_wrapped_buffer_never_join_the_newest_and_oldest_rows():
    # capacity 6: episode 0 (states 0-3) is overwritten in part by episode 1 (100-103),
    # which wraps; the rows left hold states 2, 3 of episode 0 after the newest row (101)
    buf = _buffer(6, [4, 4])
    assert buf.size == 6 and buf.ptr == 2
    left = {2: 2, 3: 1, 100: 4, 101: 3, 102: 2, 103: 1}
    _check_windows(buf, 3, lambda s: min(3, left[int(s)]))


@pytest.mark.parametrize("capacity,lengths,horizon", [(10, [8], 5), (5, [5], 3),
                                                      (5, [5, 5], 3)])
def test_a_window_never_wraps_into_its_own_episode(capacity, lengths, horizon):
    """One episode fills (or nearly fills) the buffer: its newest row is followed, mod
    capacity, by its own oldest rows, under the same id."""
    buf = _buffer(capacity, lengths)
    first = 100 * (len(lengths) - 1)
    n = lengths[-1]
    _check_windows(buf, horizon, lambda s: min(horizon, first + n - int(s)))


@pytest.mark.parametrize("capacity,lengths", [(50, [3, 5, 1, 7]), (6, [4, 4])])
def test_episode_ids_of_an_older_checkpoint_are_recovered(capacity, lengths):
    buf = _buffer(capacity, lengths)
    state = buf.state_dict()
    old = {k: v for k, v in state.items() if k not in ("episode", "episodes")}
    restored = ReplayBuffer(capacity, 2, 1, 2, np.random.default_rng(1))
    restored.load_state_dict(old)
    # the same partition of the rows into episodes (ids may be renumbered)
    a, b = buf.episode[: buf.size], restored.episode[: buf.size]
    np.testing.assert_array_equal(a[:, None] == a[None, :], b[:, None] == b[None, :])
    fresh = ReplayBuffer(capacity, 2, 1, 2, np.random.default_rng(1))
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.episode, buf.episode)
    assert fresh.episodes == buf.episodes == len(lengths)


def test_open_loop_loss_matches_a_hand_computed_case():
    """A member whose network outputs 0 predicts s + delta_mean every step."""
    cfg = ModelConfig(ensemble_size=2, hidden_layers=1, hidden_units=8)
    net = init_model(jax.random.PRNGKey(0), 2, 1, cfg)
    last = net.layers[-1]
    net = eqx.tree_at(lambda n: (n.layers[-1].weight, n.layers[-1].bias), net,
                      (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias)))
    stats = ModelStats(jnp.zeros(3), jnp.ones(3), jnp.array([0.1, -0.2]),
                       jnp.array([0.5, 2.0]), jnp.zeros(()), jnp.ones(()))
    s0 = jnp.zeros((2, 1, 2))
    acts = jnp.ones((2, 1, 3, 1))
    targets = jnp.broadcast_to(jnp.array([[0.2, 0.0], [0.1, 0.4], [0.5, -1.0]]), (2, 1, 3, 2))
    mask = jnp.broadcast_to(jnp.array([1.0, 1.0, 0.0]), (2, 1, 3))
    # predictions (0.1, -0.2), (0.2, -0.4); errors in delta-std units:
    # step 1: (-0.1/0.5)^2 + (-0.2/2)^2 = 0.05; step 2: (0.1/0.5)^2 + (-0.8/2)^2 = 0.20;
    # step 3 masked: mean 0.125 per member, summed over the 2 members
    value = open_loop_loss(net, stats, (s0, acts, targets, mask), cfg)
    assert float(value) == pytest.approx(0.25, rel=1e-5)


def _drift_buffer(rng) -> ReplayBuffer:
    """s' = s + 0.02 a + N(0, 0.05^2), the action held for each 100-step episode: a
    drift small against the noise per step, large over many (the quadruped's leg under
    its position servo, docs/notes/defaults-across-tasks.md section 5b)."""
    buf = ReplayBuffer(5000, 1, 1, 3, rng)
    for _ in range(20):
        a = np.full((100, 1), rng.uniform(-1, 1), np.float32)
        steps = 0.02 * a + 0.05 * rng.standard_normal((100, 1))
        s = np.concatenate([np.zeros((1, 1)), np.cumsum(steps, 0)]).astype(np.float32)
        z = np.zeros(100, np.float32)
        buf.add_episode({"obs": s[:-1], "act": a, "next_obs": s[1:], "reward": z, "cost": z,
                         "obs_cost": z, "terminated": z})
    return buf


def test_the_open_loop_term_learns_the_drift_the_nll_misses():
    """The same 300 model steps with and without a 10-step term: the members' noise-free
    10-step displacement against the true 0.2 a. Measured: NLL alone misses almost all
    of it (error 0.099, the drift's mean size is 0.105), the term leaves 0.035; seeds 1, 2
    gave 0.096 / 0.037 and 0.097 / 0.025."""
    buf = _drift_buffer(np.random.default_rng(0))
    cfg = ModelConfig(ensemble_size=3, hidden_layers=2, hidden_units=32, batch_size=64,
                      rollout_horizon=10, rollout_batch=16)
    stats = fit_stats(buf.view("obs"), buf.view("act"), buf.view("next_obs"),
                      buf.view("reward"))
    net0 = init_model(jax.random.PRNGKey(0), 1, 1, cfg)
    opt0 = make_model_optimizer(cfg).init(eqx.filter(net0, eqx.is_array))
    batches, weights = buf.model_batches(300, 3, 64)
    a = np.linspace(-1, 1, 21, dtype=np.float32)[:, None]

    def drift_error(net):
        out = []
        for i in range(3):  # a test: plain loops over members and steps are fine here
            s = jnp.zeros((21, 1))
            for _ in range(10):
                s = predict_next_mean(member(net, i), stats, s, a, cfg)
            out.append(float(jnp.mean(jnp.abs(s - 0.2 * a))))
        return float(np.mean(out))

    errors, traces = [], []
    for windows in (None, buf.model_windows(300, 3, 16, 10)):
        net, _, nll = model_train(net0, opt0, stats, batches, weights, cfg, windows)
        errors.append(drift_error(net))
        traces.append(np.asarray(nll))
    assert errors[1] < 0.5 * errors[0], errors
    # the logged trace is the NLL at every horizon, finite
    assert np.all(np.isfinite(traces[1]))
    first = {k: v[0] for k, v in batches.items()}
    assert traces[1][0] == pytest.approx(float(model_nll(net0, stats, first, weights[0], cfg)),
                                         rel=1e-5)


@pytest.mark.parametrize("item", ["model.rollout_horizon=0", "model.rollout_batch=0"])
def test_rollout_keys_are_validated(item):
    with pytest.raises(ConfigError, match=item.split("=")[0] + " must be > 0"):
        CASEConfig().with_overrides([item])
