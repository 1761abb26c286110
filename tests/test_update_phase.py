"""The fused update phase computes what the per-step loop computed, and nothing
recompiles once training is warm."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY
from jax._src import dispatch, monitoring

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.actor import behaviour_kl
from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.update import actor_step, critic_step, key_chain, update_pairs
from case_rl.errors import InputError
from case_rl.training.trainer import Trainer

SMALL = ["model.ensemble_size=3", "model.hidden_units=32", "critic.hidden_units=32",
         "actor.hidden_units=32", "critic.batch_size=16", "actor.batch_size=16"]


def _agent(extra=()):
    cfg = CASEConfig().with_overrides(SMALL + list(extra))
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(3), 0.5, 0.1)
    return agent, cfg


def test_key_chain_is_the_stream_of_successive_splits():
    key = jax.random.PRNGKey(7)
    final, subs = key_chain(key, 4)
    for i in range(4):
        key, sub = jax.random.split(key)
        np.testing.assert_array_equal(np.asarray(subs[i]), np.asarray(sub))
    np.testing.assert_array_equal(np.asarray(final), np.asarray(key))


@pytest.mark.parametrize("k_critic", [1, 2])
def test_update_pairs_match_the_per_step_loop(k_critic):
    """Each fused pair is ``critic.steps_per_pair`` critic steps, then one actor step."""
    agent, cfg = _agent([f"critic.steps_per_pair={k_critic}"])
    rng = np.random.default_rng(0)
    n_up = 3
    starts = jnp.asarray(rng.normal(size=(n_up, k_critic, 16, 6)), jnp.float32)
    start_costs = jnp.asarray(rng.uniform(size=(n_up, k_critic, 16)) < 0.3, jnp.float32)
    safe = jnp.asarray(rng.normal(size=(n_up, 16, 6)), jnp.float32)
    _, keys = key_chain(jax.random.PRNGKey(11), (k_critic + 1) * n_up)
    keys = keys.reshape((n_up, k_critic + 1) + keys.shape[1:])

    # the pre-fusion loop: jitted critic steps, then one actor step, per pair
    params, c_opt, p_opt = agent.params, agent.opt_states.critics, agent.opt_states.policy
    cs, acs = eqx.filter_jit(critic_step), eqx.filter_jit(actor_step)
    for j in range(n_up):
        for i in range(k_critic):
            params, c_opt, c_info = cs(params, c_opt, starts[j, i], start_costs[j, i],
                                       keys[j, i], cfg)
        params, p_opt, a_info = acs(params, p_opt, safe[j], keys[j, k_critic], cfg, 0.1)
    loop_info = {**c_info, **a_info}

    fused, fc_opt, fp_opt, info = eqx.filter_jit(update_pairs)(
        agent.params, agent.opt_states.critics, agent.opt_states.policy, starts, start_costs,
        safe, keys, cfg, 0.1)
    a = jax.tree_util.tree_leaves(eqx.filter((params, c_opt, p_opt), eqx.is_array))
    b = jax.tree_util.tree_leaves(eqx.filter((fused, fc_opt, fp_opt), eqx.is_array))
    assert len(a) == len(b) and len(a) > 20
    moved = 0
    for x, y, x0 in zip(a, b, jax.tree_util.tree_leaves(
            eqx.filter((agent.params, agent.opt_states.critics, agent.opt_states.policy),
                       eqx.is_array))):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=2e-5, atol=2e-6)
        moved += not np.array_equal(np.asarray(x), np.asarray(x0))
    assert moved > 10  # the comparison is between trained parameters, not initial ones
    for k, v in loop_info.items():
        np.testing.assert_allclose(float(info[k]), float(v), rtol=2e-5, atol=2e-6)


def test_trust_region_keeps_the_updated_policy_near_the_behaviour_policy():
    """actor.trust_region alpha: the same pairs with alpha = 100 end nearer (KL) to the
    policy passed as ``behaviour`` than with alpha = 0, and report that KL."""
    rng = np.random.default_rng(1)
    n_up = 6
    starts = jnp.asarray(rng.normal(size=(n_up, 1, 16, 6)), jnp.float32)
    start_costs = jnp.zeros((n_up, 1, 16), jnp.float32)
    safe = jnp.asarray(rng.normal(size=(n_up, 16, 6)), jnp.float32)
    _, keys = key_chain(jax.random.PRNGKey(5), 2 * n_up)
    keys = keys.reshape((n_up, 2) + keys.shape[1:])
    kls = {}
    for alpha in (0.0, 100.0):
        agent, cfg = _agent([f"actor.trust_region={alpha}", "actor.learning_rate=0.01"])
        fused, _, _, info = eqx.filter_jit(update_pairs)(
            agent.params, agent.opt_states.critics, agent.opt_states.policy, starts,
            start_costs, safe, keys, cfg, 0.1, behaviour=agent.params.policy)
        kls[alpha] = float(behaviour_kl(fused.policy, agent.params.policy,
                                        safe.reshape(-1, 6), cfg.actor, fused.stats))
        if alpha > 0:  # logged: the last pair's batch, before its step
            assert float(info["behaviour_kl"]) > 0
    assert kls[100.0] < 0.5 * kls[0.0], kls
    agent, cfg = _agent(["actor.trust_region=1"])
    with pytest.raises(InputError, match="needs the behaviour policy"):
        eqx.filter_jit(update_pairs)(agent.params, agent.opt_states.critics,
                                     agent.opt_states.policy, starts, start_costs, safe,
                                     keys, cfg, 0.1)


def _compiled_after_warm_up(tmp_path, extra=()):
    """(trainer, names of the functions lowered to MLIR during episodes 4-6), after 3
    episodes of warm-up: the first update, the first filtered episode, one more for shapes."""
    cfg = CASEConfig().with_overrides(TINY + ["filter.warmup_episodes=1",
                                              "train.total_steps=100000", *extra])
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    for _ in range(3):
        trainer.train_episode()
    lowered = []

    def listen(event, duration, **kwargs):
        if event == dispatch.JAXPR_TO_MLIR_MODULE_EVENT:
            lowered.append(kwargs.get("fun_name", "?"))

    monitoring.register_event_duration_secs_listener(listen)
    try:
        for _ in range(3):
            trainer.train_episode()
    finally:
        monitoring.unregister_event_duration_listener(listen)
    return trainer, lowered


def test_no_recompilation_after_warm_up(tmp_path):
    trainer, lowered = _compiled_after_warm_up(tmp_path)
    assert trainer.episode == 6
    assert lowered == [], f"compiled again after warm-up: {lowered}"


def test_decision_follows_a_changed_eps_safe():
    agent, _ = _agent()
    obs = np.zeros(6, np.float32)
    agent.eps_safe = float("inf")
    assert not bool(agent.act(obs, explore=False)[2].triggered)
    agent.eps_safe = -float("inf")  # same parameters, another threshold: recompiled
    assert bool(agent.act(obs, explore=False)[2].triggered)


def test_update_chunks_keep_the_rate_over_episodes_of_any_length():
    from case_rl.agents.case.update import UPDATE_CHUNK, update_chunks

    assert UPDATE_CHUNK == 25
    assert update_chunks(CASEConfig().train, 1000, 1000) == [25] * 20  # default: 0.5 a step
    per_episode = CASEConfig().with_overrides(["train.updates_per_step=null"]).train
    assert update_chunks(per_episode, 1000, 1000) == [100]  # case-paper: 100 per episode
    rate = CASEConfig().with_overrides(["train.updates_per_step=0.1"]).train
    assert update_chunks(rate, 1000, 1000) == [25] * 4  # 0.1 x 1 000 = 100 pairs
    # 30-step episodes (Hopper falling): 3 pairs owed each, one chunk once 25 are owed
    added, chunks = 0, []
    for _ in range(20):
        added += 30
        chunks.append(len(update_chunks(rate, added, 30)))
    assert chunks == [0] * 8 + [1] + [0] * 7 + [1] + [0] * 3  # at 270 and 510 steps
    assert sum(chunks) * 25 == int(0.1 * 600 / 25) * 25  # 50 pairs owed after 600 steps


@pytest.mark.parametrize("extra", [[], ["critic.steps_per_pair=2"]])
def test_updates_per_step_runs_without_recompiling(tmp_path, extra):
    """Episodes of different lengths share one compiled update call per chunk (with one
    critic step per pair, and with two: the agent's draws for them, end to end)."""
    trainer, lowered = _compiled_after_warm_up(tmp_path, ["train.updates_per_step=0.2",
                                                          *extra])
    assert lowered == [], f"compiled again after warm-up: {lowered}"
    assert trainer.buffer.added == trainer.env_steps


def test_model_steps_follow_the_env_steps_collected():
    from case_rl.models.training import MODEL_CHUNK, model_steps

    assert MODEL_CHUNK == 50
    case = CASEConfig().model
    assert case.updates_per_step == 1.0  # CASE's default: one NLL step per env step
    assert model_steps(case, 1000, 1000) == [50] * 20  # a 1 000-step episode: 1 000 steps
    assert model_steps(case, 2000, 1000) == [50] * 20
    # 30-step episodes: a chunk whenever the steps so far pass a multiple of 50
    added, chunks = 0, []
    for _ in range(10):
        added += 30
        chunks.append(len(model_steps(case, added, 30)))
    assert chunks == [0, 1, 0, 1, 1, 0, 1, 0, 1, 1]  # at 60, 120, 150, 210, 270, 300
    assert sum(chunks) * 50 == 300  # exact over the run: 1 x 300 env steps
    per_episode = CASEConfig().with_overrides(["model.updates_per_step=null"]).model
    assert model_steps(per_episode, 1000, 1000) == [100]  # the paper-era per-episode count
    from case_rl.algos import default_config

    assert default_config("safe-loop").model.updates_per_step is None  # baselines unchanged


def test_case_update_takes_the_owed_model_steps(tmp_path):
    """A real CASE update on quad2d: the model's optimiser counts one step per env step."""
    cfg = CASEConfig().with_overrides([s for s in TINY if "model.updates_per" not in s]
                                      + ["train.total_steps=100", "train.max_episode_steps=100"])
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    trainer.train()
    counts = [int(x) for x in jax.tree_util.tree_leaves(trainer.agent.opt_states.model)
              if hasattr(x, "dtype") and x.dtype == jnp.int32 and x.ndim == 0]
    # one step per env step, in whole chunks of 50, over however many episodes it took
    assert trainer.env_steps >= 100
    assert counts == [trainer.env_steps // 50 * 50], (counts, trainer.env_steps)
