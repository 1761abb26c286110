"""critic.safety_anchor: the safety critic's second regression on what real episodes
realized (the buffer's discounted cost-to-go, hand-computed), and that it pulls a
bootstrapped offset toward the realized value."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.critics import ensemble_values, realized_safety_targets
from case_rl.agents.case.update import critic_step
from case_rl.config import ConfigError
from case_rl.data.replay import ReplayBuffer

SMALL = ["model.ensemble_size=3", "model.hidden_units=32", "critic.hidden_units=32",
         "actor.hidden_units=32", "critic.batch_size=16", "actor.batch_size=16"]


def _episode(costs, start):
    n = len(costs)
    obs = np.arange(start, start + n, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    return {"obs": obs, "next_obs": obs + 1, "act": np.zeros((n, 1), np.float32),
            "reward": np.zeros(n, np.float32), "cost": np.zeros(n, np.float32),
            "obs_cost": np.asarray(costs, np.float32), "terminated": np.zeros(n, np.float32)}


def test_realized_cost_to_go_by_hand():
    buf = ReplayBuffer(10, 2, 1, 2, np.random.default_rng(0))
    buf.add_episode(_episode([0, 1, 0], 0))
    buf.add_episode(_episode([1, 1], 10))
    ctg, disc, end = buf.realized_cost_to_go(0.5)
    # episode 1: G_0 = 0 + 0.5 * 1 + 0.25 * 0, G_1 = 1, G_2 = 0; episode 2: 1 + 0.5, 1
    np.testing.assert_allclose(ctg, [0.5, 1.0, 0.0, 1.5, 1.0])
    np.testing.assert_allclose(disc, [0.125, 0.25, 0.5, 0.25, 0.5])
    np.testing.assert_array_equal(end, [2, 2, 2, 4, 4])  # rows whose next_obs is s_T


def test_realized_cost_to_go_across_the_ring_wrap():
    """Capacity 4: the second episode's last row overwrites the first's first row."""
    buf = ReplayBuffer(4, 2, 1, 2, np.random.default_rng(0))
    buf.add_episode(_episode([0, 1, 0], 0))
    buf.add_episode(_episode([1, 1], 10))  # rows 3, 0
    ctg, disc, end = buf.realized_cost_to_go(0.5)
    # rows 1, 2: episode 1's t = 1, 2; row 3: episode 2's t = 0; row 0: its t = 1
    np.testing.assert_allclose(ctg, [1.0, 1.0, 0.0, 1.5])
    np.testing.assert_allclose(disc, [0.5, 0.25, 0.5, 0.25])
    np.testing.assert_array_equal(end, [0, 2, 2, 0])
    buf.add_episode(_episode([0], 20))  # the cache follows the buffer
    assert buf.realized_cost_to_go(0.5)[0][1] == 0.0


def test_start_states_carry_their_realized_costs_without_extra_draws():
    buf = ReplayBuffer(10, 2, 1, 2, np.random.default_rng(0))
    buf.add_episode(_episode([0, 1, 0, 0], 0))
    twin = ReplayBuffer(10, 2, 1, 2, np.random.default_rng(0))
    twin.add_episode(_episode([0, 1, 0, 0], 0))
    obs, costs, (ctg, disc, s_end) = buf.start_states(3, 5, False, True, realized_gamma=0.9)
    obs2, costs2 = twin.start_states(3, 5, False, True)
    np.testing.assert_array_equal(obs, obs2)  # the same draws as without it
    np.testing.assert_array_equal(costs, costs2)
    t = obs[..., 0].astype(int)  # obs encodes the step index here
    full_ctg, full_disc, _ = buf.realized_cost_to_go(0.9)
    np.testing.assert_allclose(ctg, full_ctg[t], rtol=1e-6)
    np.testing.assert_allclose(disc, full_disc[t], rtol=1e-6)
    np.testing.assert_array_equal(s_end, np.full_like(s_end, 4.0))  # s_T of the episode


def _agent(extra=()):
    cfg = CASEConfig().with_overrides(SMALL + list(extra))
    return CASEAgent(cfg, 6, 2, jax.random.PRNGKey(3), 0.5, 0.1), cfg


def test_realized_targets_bootstrap_the_rest_with_each_members_target():
    agent, cfg = _agent()
    rng = np.random.default_rng(1)
    ctg = jnp.asarray(rng.uniform(size=8), jnp.float32)
    disc = jnp.asarray(rng.uniform(size=8), jnp.float32)
    s_end = jnp.asarray(rng.normal(size=(8, 6)), jnp.float32)
    p = agent.params
    targets = realized_safety_targets(p.safety_target, (ctg, disc, s_end), p.stats,
                                      cfg.critic, 3)
    v_end = ensemble_values(p.safety_target, jnp.broadcast_to(s_end, (3, 8, 6)), p.stats,
                            cfg.critic)
    assert targets.shape == (3, 8)
    np.testing.assert_allclose(np.asarray(targets),
                               np.asarray(ctg[None] + disc[None] * v_end), rtol=1e-6)
    assert float(jnp.std(v_end, axis=0).mean()) > 1e-4  # the members differ: a real check


def _offset_after(anchor: float, steps: int = 60) -> float:
    """Mean |V_i(s)| over members at real starts whose realized cost-to-go is 0 (no cost
    anywhere, s_T's bootstrap discounted to nothing), after ``steps`` critic steps from
    a safety critic whose members start offset by +2."""
    agent, cfg = _agent([f"critic.safety_anchor={anchor}"])
    p = agent.params
    p = eqx.tree_at(lambda q: q.safety.layers[-1].bias, p, p.safety.layers[-1].bias + 2.0)
    p = eqx.tree_at(lambda q: q.safety_target.layers[-1].bias, p,
                    p.safety_target.layers[-1].bias + 2.0)
    rng = np.random.default_rng(2)
    starts = jnp.asarray(rng.normal(size=(16, 6)), jnp.float32)
    zeros = jnp.zeros(16, jnp.float32)
    realized = (zeros, jnp.full(16, 1e-6, jnp.float32), starts)
    opt, key = agent.opt_states.critics, jax.random.PRNGKey(0)
    step = eqx.filter_jit(critic_step)
    for _ in range(steps):
        key, sub = jax.random.split(key)
        p, opt, _ = step(p, opt, starts, zeros, sub, cfg, None, realized)
    v = ensemble_values(p.safety, jnp.broadcast_to(starts, (3, 16, 6)), p.stats, cfg.critic)
    return float(jnp.abs(v).mean())


def test_the_anchor_pulls_a_bootstrapped_offset_to_the_realized_value():
    """Imagined targets alone keep ~0.7 of a shared offset (gamma_safe 0.9, lambda 0.75);
    the anchor regresses the same states on their realized 0."""
    free, anchored = _offset_after(0.0), _offset_after(1.0)
    assert anchored < 0.5 * free, (anchored, free)


@pytest.mark.parametrize("bad", ["-1", "nan", "inf"])
def test_a_bad_anchor_weight_is_refused(bad):
    with pytest.raises(ConfigError, match="critic.safety_anchor"):
        CASEConfig().with_overrides([f"critic.safety_anchor={bad}"])
