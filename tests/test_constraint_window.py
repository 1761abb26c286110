"""actor.constraint_window: lambda's step measures eq. (3)'s constraint on rollouts from the
safe states among the last N env steps; the policy's own update is unchanged."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.actor import actor_loss, lagrange_update
from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.update import actor_step
from case_rl.config import ConfigError
from case_rl.data.replay import ReplayBuffer

SMALL = ["model.ensemble_size=3", "model.hidden_units=32", "critic.hidden_units=32",
         "actor.hidden_units=32", "critic.batch_size=16", "actor.batch_size=16",
         "actor.lagrange_lr=0.5"]


def _episode(obs, obs_cost):
    n = len(obs)
    return {"obs": obs, "act": np.zeros((n, 1)), "reward": np.zeros(n), "cost": np.zeros(n),
            "obs_cost": obs_cost, "terminated": np.zeros(n), "next_obs": obs + 1}


def test_recent_starts_come_from_the_last_rows_of_a_wrapped_buffer():
    buf = ReplayBuffer(50, obs_dim=1, act_dim=1, members=2, rng=np.random.default_rng(0))
    for start in (0, 30):  # 60 rows into 50: the ring wraps, rows 10..59 stay
        obs = np.arange(start, start + 30, dtype=np.float32)[:, None]
        buf.add_episode(_episode(obs, (obs[:, 0] % 4 == 0).astype(np.float32)))
    recent = buf.start_states(20, 32, safe_only=True, recent=12)[..., 0].astype(int)
    assert set(np.unique(recent)) == {v for v in range(48, 60) if v % 4}  # all drawn
    whole = buf.start_states(20, 32, safe_only=True)[..., 0].astype(int)
    assert whole.min() < 48  # without the window the old rows are drawn: the check can fail


def test_recent_window_without_a_safe_state_falls_back_to_the_whole_buffer():
    buf = ReplayBuffer(40, obs_dim=1, act_dim=1, members=2, rng=np.random.default_rng(1))
    buf.add_episode(_episode(np.arange(10, dtype=np.float32)[:, None], np.zeros(10)))
    buf.add_episode(_episode(np.arange(10, 20, dtype=np.float32)[:, None], np.ones(10)))
    starts = buf.start_states(5, 16, safe_only=True, recent=10)[..., 0]
    assert np.all(starts < 10)  # the old safe states: the policy now violates everywhere


def _agent(extra=()):
    cfg = CASEConfig().with_overrides(SMALL + list(extra))
    return CASEAgent(cfg, 6, 2, jax.random.PRNGKey(3), 0.5, 0.1), cfg


def test_lambda_reads_the_constraint_of_the_window_states_and_the_policy_does_not():
    agent, cfg = _agent()
    rng = np.random.default_rng(0)
    safe = jnp.asarray(rng.normal(size=(16, 6)), jnp.float32)
    recent = jnp.asarray(3.0 + rng.normal(size=(16, 6)), jnp.float32)  # elsewhere
    key = jax.random.PRNGKey(5)
    # lambda above 0, so that the constraint's value moves it either way
    params = eqx.tree_at(lambda p: p.lagrange, agent.params, jnp.asarray(1.0))
    step = eqx.filter_jit(actor_step)
    plain, _, plain_info = step(params, agent.opt_states.policy, safe, key, cfg, 0.1)
    windowed, _, info = step(params, agent.opt_states.policy, safe, key, cfg, 0.1,
                             constraint_starts=recent)
    others = (params.model, params.value, params.safety, params.stats)
    cfgs = (cfg.model, cfg.critic, cfg.actor, None)
    c_recent = actor_loss(params.policy, others, recent, key, params.lagrange, cfgs)[1][
        "cost_return"]
    c_safe = actor_loss(params.policy, others, safe, key, params.lagrange, cfgs)[1][
        "cost_return"]
    assert abs(float(c_recent) - float(c_safe)) > 1e-4  # the two pools differ here
    np.testing.assert_allclose(float(info["constraint_return"]), float(c_recent), rtol=1e-5)
    np.testing.assert_allclose(float(windowed.lagrange),
                               float(lagrange_update(1.0, c_recent, 0.1, 0.5)), rtol=1e-5)
    np.testing.assert_allclose(float(plain.lagrange),
                               float(lagrange_update(1.0, c_safe, 0.1, 0.5)), rtol=1e-5)
    # eq. (3)'s gradient step on the policy still reads the whole buffer's safe starts
    for a, b in zip(jax.tree_util.tree_leaves(eqx.filter(plain.policy, eqx.is_array)),
                    jax.tree_util.tree_leaves(eqx.filter(windowed.policy, eqx.is_array))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(plain_info["cost_return"]) == pytest.approx(float(info["cost_return"]))


def test_run_pairs_with_a_window_updates_and_moves_lambda_by_the_window_only():
    agent, _ = _agent(["actor.constraint_window=8", "actor.lagrange_init=1.0"])
    twin, _ = _agent(["actor.lagrange_init=1.0"])
    buf = ReplayBuffer(64, obs_dim=6, act_dim=2, members=3, rng=np.random.default_rng(2))
    twin_buf = ReplayBuffer(64, obs_dim=6, act_dim=2, members=3, rng=np.random.default_rng(2))
    for b in (buf, twin_buf):
        rng = np.random.default_rng(4)
        for shift in (0.0, 4.0):
            n = 20
            b.add_episode({"obs": (shift + rng.normal(size=(n, 6))).astype(np.float32),
                           "act": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
                           "reward": np.zeros(n), "cost": np.zeros(n),
                           "obs_cost": np.zeros(n), "terminated": np.zeros(n),
                           "next_obs": (shift + rng.normal(size=(n, 6))).astype(np.float32)})
    info = agent.run_pairs(buf, 2)
    twin_info = twin.run_pairs(twin_buf, 2)
    assert "constraint_return" in info and "constraint_return" not in twin_info
    assert np.isfinite(float(agent.params.lagrange))
    assert float(agent.params.lagrange) != pytest.approx(float(twin.params.lagrange))


@pytest.mark.parametrize("bad", ["0", "-5", "2.5", "true"])
def test_constraint_window_must_be_a_positive_whole_number(bad):
    with pytest.raises(ConfigError, match="actor.constraint_window"):
        CASEConfig().with_overrides([f"actor.constraint_window={bad}"])
