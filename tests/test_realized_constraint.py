"""actor.constraint_source=realized: lambda's SGD step reads the real episodes' mean
gamma_safe-discounted cost-to-go over the last N env steps instead of eq. (3)'s imagined C."""

import jax
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.config import ConfigError
from case_rl.data.replay import ReplayBuffer


def _buffer(episodes, seed=0):
    buf = ReplayBuffer(64, obs_dim=6, act_dim=2, members=3, rng=np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    for obs_cost in episodes:
        n = len(obs_cost)
        buf.add_episode({"obs": rng.normal(size=(n, 6)).astype(np.float32),
                         "act": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
                         "reward": np.zeros(n), "cost": np.zeros(n),
                         "obs_cost": np.asarray(obs_cost, np.float32),
                         "terminated": np.zeros(n),
                         "next_obs": rng.normal(size=(n, 6)).astype(np.float32)})
    return buf


def test_recent_cost_to_go_by_hand():
    # one episode I(s) = 0, 1, 0, 1 at gamma 0.5: G = 0.625, 1.25, 0.5, 1 (reset at its end)
    buf = _buffer([[0, 0, 0], [0, 1, 0, 1]])
    assert buf.recent_cost_to_go(0.5, 2) == pytest.approx(0.75)
    assert buf.recent_cost_to_go(0.5, 4) == pytest.approx((0.625 + 1.25 + 0.5 + 1) / 4)
    # the older episode's rows, all 0, and no cost carried across the episode boundary
    assert buf.recent_cost_to_go(0.5, 7) == pytest.approx((0.625 + 1.25 + 0.5 + 1) / 7)


SMALL = ["model.ensemble_size=3", "model.hidden_units=32", "critic.hidden_units=32",
         "actor.hidden_units=32", "critic.batch_size=16", "actor.batch_size=16",
         "actor.lagrange_init=1.0", "actor.lagrange_lr=0.5", "critic.safety_gamma=0.5"]


@pytest.mark.parametrize("costs, expected", [
    # the last 4 rows' realized C is 0.84375 (above): two steps of 0.5 x (0.84375 - 0.1)
    ([[0, 0, 0], [0, 1, 0, 1]], 1.0 + 2 * 0.5 * (0.84375 - 0.1)),
    # no cost: two steps of 0.5 x (0 - 0.1)
    ([[0, 0, 0], [0, 0, 0, 0]], 1.0 - 2 * 0.5 * 0.1),
])
def test_lambda_steps_on_the_realized_constraint(costs, expected):
    cfg = CASEConfig().with_overrides(SMALL + ["actor.constraint_source=realized",
                                               "actor.constraint_window=4"])
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), 0.5, 0.1)
    info = agent.run_pairs(_buffer(costs), 2)
    assert float(agent.params.lagrange) == pytest.approx(expected, rel=1e-5)
    assert info["constraint_return"] == pytest.approx(
        0.84375 if sum(map(sum, costs)) else 0.0, rel=1e-5)


def test_the_policy_step_is_the_papers():
    """Only lambda's measure changes: the policy's first update is the same."""
    policies = []
    for source in ("imagined", "realized"):
        cfg = CASEConfig().with_overrides(SMALL + [f"actor.constraint_source={source}"])
        agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), 0.5, 0.1)
        agent.run_pairs(_buffer([[0, 1, 0, 1]]), 1)
        policies.append(jax.tree_util.tree_leaves(agent.params.policy))
    for a, b in zip(*policies):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_unknown_source_is_refused():
    with pytest.raises(ConfigError, match="actor.constraint_source"):
        CASEConfig().with_overrides(["actor.constraint_source=episodes"])
