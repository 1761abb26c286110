"""Eq. (3): tail-only objective, 1/(1 + lambda), the multiplier update, safe starts."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.actor import (
    behaviour_kl,
    constrained_objective,
    gaussian_kl,
    lagrange_update,
    pessimistic_return,
)
from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.config import ActorConfig
from case_rl.config import ConfigError
from case_rl.core.policy import init_policy
from case_rl.data.replay import ReplayBuffer


def test_tail_only_objective_and_normalisation():
    returns = jnp.array([[100.0, 100.0], [100.0, 100.0], [2.0, 4.0], [6.0, 8.0]])  # [H=4, N=2]
    costs = jnp.array([[9.0, 9.0], [9.0, 9.0], [1.0, 0.0], [0.0, 3.0]])
    lam, k = 0.5, 2
    obj, c_tail = constrained_objective(returns, costs, lam, k)
    # by hand: tail rows 2..3 only; mean(R - lam C) = mean(2-0.5, 4, 6, 8-1.5) = 4.5
    assert float(obj) == pytest.approx(4.5 / 1.5)
    assert float(c_tail) == pytest.approx(1.0)
    # the first k steps do not enter: changing them changes nothing
    obj2, _ = constrained_objective(returns.at[:2].set(-1e6), costs.at[:2].set(1e6), lam, k)
    assert float(obj2) == pytest.approx(float(obj))
    # lambda = 0: plain mean tail return
    obj0, _ = constrained_objective(returns, costs, 0.0, k)
    assert float(obj0) == pytest.approx(5.0)


def test_pessimistic_return_is_mean_less_kappa_std_over_members():
    # [B=2, H=1, N=2]: members 1 and 3 on the first start, 5 and 5 on the second
    returns = jnp.array([[[1.0, 5.0]], [[3.0, 5.0]]])
    # by hand: means 2 and 5, population stds 1 and 0
    np.testing.assert_allclose(pessimistic_return(returns, 0.0), [[2.0, 5.0]])
    np.testing.assert_allclose(pessimistic_return(returns, 1.5), [[2.0 - 1.5, 5.0]])
    with pytest.raises(ConfigError, match="reward_pessimism must be >= 0"):
        ActorConfig(reward_pessimism=-1.0).validate()


def test_gaussian_kl_by_hand():
    # KL(N(0, 1) || N(1, 2^2)) = log 2 + (1 + 1) / (2 * 4) - 1/2 = 0.44315
    kl = gaussian_kl(jnp.zeros(1), jnp.zeros(1), jnp.ones(1), jnp.log(2.0) * jnp.ones(1))
    assert float(kl) == pytest.approx(np.log(2) + 0.25 - 0.5, rel=1e-6)
    assert float(gaussian_kl(jnp.ones(3), -jnp.ones(3), jnp.ones(3), -jnp.ones(3))) == 0.0


def _constant_policy(mu):
    """A policy whose pre-tanh mean is ``mu`` and whose raw log-std output is 0 on every
    state (the last layer's weights zeroed): log-std = (min + max) / 2 = -2 at the defaults."""
    pol = init_policy(jax.random.PRNGKey(0), 3, 2, ActorConfig())
    bias = jnp.concatenate([jnp.asarray(mu, jnp.float32), jnp.zeros(2)])
    return eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), pol,
                       (jnp.zeros_like(pol.layers[-1].weight), bias))


def test_behaviour_kl_by_hand_and_its_config_error():
    states = jnp.asarray(np.random.default_rng(0).normal(size=(5, 3)), jnp.float32)
    old, new = _constant_policy([0.0, 0.0]), _constant_policy([0.1, -0.1])
    # same std e^-2 on both dims: KL = sum 0.1^2 / (2 e^-4) = 0.01 e^4
    assert float(behaviour_kl(new, old, states, ActorConfig(), None)) == pytest.approx(
        0.01 * np.exp(4), rel=1e-5)
    assert float(behaviour_kl(old, old, states, ActorConfig(), None)) == 0.0
    with pytest.raises(ConfigError, match="trust_region must be >= 0"):
        ActorConfig(trust_region=-0.5).validate()


def test_lagrange_rises_when_cost_exceeds_limit_and_falls_to_zero():
    lam = jnp.asarray(0.0)
    for _ in range(10):
        lam = lagrange_update(lam, constraint_value=2.0, cost_limit=0.5, lr=0.1)
    assert float(lam) == pytest.approx(10 * 0.1 * 1.5)
    for _ in range(100):
        lam = lagrange_update(lam, constraint_value=0.0, cost_limit=0.5, lr=0.1)
    assert float(lam) == 0.0  # projected onto lambda >= 0, never negative


def test_safe_start_sampling_never_uses_unsafe_states():
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(100, obs_dim=1, act_dim=1, members=3, rng=rng)
    n = 40
    obs = np.arange(n, dtype=np.float32)[:, None]
    obs_cost = (np.arange(n) % 3 == 0).astype(np.float32)  # every third state unsafe
    buf.add_episode({"obs": obs, "act": np.zeros((n, 1)), "reward": np.zeros(n),
                     "cost": np.zeros(n), "obs_cost": obs_cost, "terminated": np.zeros(n),
                     "next_obs": obs + 1})
    starts = buf.start_states(50, 64, safe_only=True)
    assert starts.shape == (50, 64, 1)
    assert not np.any(starts[..., 0].astype(int) % 3 == 0)
    all_starts = buf.start_states(50, 64, safe_only=False)
    assert np.any(all_starts[..., 0].astype(int) % 3 == 0)  # the check above can fail


def test_safe_start_sampling_errors_without_safe_states():
    buf = ReplayBuffer(10, 1, 1, 2, np.random.default_rng(0))
    buf.add_episode({"obs": np.zeros((3, 1)), "act": np.zeros((3, 1)), "reward": np.zeros(3),
                     "cost": np.ones(3), "obs_cost": np.ones(3), "terminated": np.zeros(3),
                     "next_obs": np.zeros((3, 1))})
    with pytest.raises(RuntimeError, match="no safe state"):
        buf.start_states(1, 4, safe_only=True)


@pytest.mark.parametrize("start_states", ["safe", "all"])
def test_actor_start_states_option_picks_the_pool(start_states):
    """actor.start_states: "safe" (eq. 3) starts the actor only at safe states, so a buffer
    with none is an error; "all" also starts it at unsafe ones and updates."""
    cfg = CASEConfig().with_overrides(["model.ensemble_size=2", "model.hidden_units=16",
                                       "critic.hidden_units=16", "actor.hidden_units=16",
                                       "critic.batch_size=4", "actor.batch_size=4",
                                       f"actor.start_states={start_states}"])
    agent = CASEAgent(cfg, 1, 1, jax.random.PRNGKey(0), 0.5, 0.1)
    buf = ReplayBuffer(10, 1, 1, 2, np.random.default_rng(0))
    buf.add_episode({"obs": np.zeros((3, 1)), "act": np.zeros((3, 1)), "reward": np.zeros(3),
                     "cost": np.ones(3), "obs_cost": np.ones(3), "terminated": np.zeros(3),
                     "next_obs": np.zeros((3, 1))})
    before = agent.params.policy
    if start_states == "safe":
        with pytest.raises(RuntimeError, match="no safe state"):
            agent.run_pairs(buf, 2)
    else:
        agent.run_pairs(buf, 2)
        moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                                       eqx.filter(agent.params.policy, eqx.is_array),
                                       eqx.filter(before, eqx.is_array))
        assert max(jax.tree_util.tree_leaves(moved)) > 0
