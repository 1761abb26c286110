"""actor.intervention_starts: a share of eq. (3)'s safe starts drawn from the safe states
where the filter replaced the policy's action; lambda's step still reads uniform starts."""

import equinox as eqx
import jax
import numpy as np
import pytest

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.config import ConfigError
from case_rl.data.replay import ReplayBuffer


def _buffer(acted_rows, seed=0):
    """40 rows, obs = row index; rows in ``acted_rows`` had their action replaced; rows
    whose index is a multiple of 5 are unsafe (I(s) = 1)."""
    buf = ReplayBuffer(64, obs_dim=1, act_dim=2, members=2, rng=np.random.default_rng(seed))
    n = 40
    obs = np.arange(n, dtype=np.float32)[:, None]
    act = np.zeros((n, 2), np.float32)
    pol = act.copy()
    pol[list(acted_rows), 1] = 0.5  # the policy proposed another action there
    buf.add_episode({"obs": obs, "act": act, "policy_act": pol, "reward": np.zeros(n),
                     "cost": np.zeros(n), "obs_cost": (np.arange(n) % 5 == 0).astype(float),
                     "terminated": np.zeros(n), "next_obs": obs + 1})
    return buf


def test_the_share_is_drawn_from_the_safe_states_the_filter_acted_on():
    acted = [3, 10, 17, 25]  # 10 and 25 are unsafe, so only 3 and 17 qualify
    starts = _buffer(acted).start_states(50, 8, safe_only=True, intervened=0.25)[..., 0]
    first = starts[:, :2].astype(int)  # round(0.25 * 8) = 2 of each row's 8
    assert set(np.unique(first)) == {3, 17}
    rest = starts[:, 2:].astype(int)
    assert np.all(rest % 5 != 0) and len(np.unique(rest)) > 10  # uniform over safe rows


def test_without_acted_states_the_draw_is_the_uniform_one():
    plain = _buffer([], seed=3).start_states(10, 8, safe_only=True)
    shared = _buffer([], seed=3).start_states(10, 8, safe_only=True, intervened=0.5)
    np.testing.assert_array_equal(plain, shared)


SMALL = ["model.ensemble_size=3", "model.hidden_units=32", "critic.hidden_units=32",
         "actor.hidden_units=32", "critic.batch_size=16", "actor.batch_size=16",
         "actor.lagrange_init=1.0"]


def _agent(extra=()):
    cfg = CASEConfig().with_overrides(SMALL + list(extra))
    return CASEAgent(cfg, 1, 2, jax.random.PRNGKey(0), 0.5, 0.1)


def test_run_pairs_reads_lambdas_constraint_on_separate_uniform_starts():
    info = _agent(["actor.intervention_starts=0.5"]).run_pairs(_buffer([3, 17]), 2)
    assert "constraint_return" in info and np.isfinite(info["constraint_return"])


@pytest.mark.parametrize("acted, same", [([], True), ([3, 17], False)])
def test_the_run_is_the_papers_until_the_filter_first_acts(acted, same):
    shared, plain = _agent(["actor.intervention_starts=0.5"]), _agent()
    shared.run_pairs(_buffer(acted, seed=5), 2)
    plain.run_pairs(_buffer(acted, seed=5), 2)
    leaves = [jax.tree_util.tree_leaves(eqx.filter(a.params, eqx.is_array))
              for a in (shared, plain)]
    equal = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(*leaves))
    assert equal == same  # bit for bit without acted states; apart once there are some


@pytest.mark.parametrize("bad", ["-0.1", "1.5"])
def test_intervention_starts_must_be_a_share(bad):
    with pytest.raises(ConfigError, match="actor.intervention_starts"):
        CASEConfig().with_overrides([f"actor.intervention_starts={bad}"])
