"""A safety mechanism never fails open, and nothing outside the task's action box or of the
wrong shape leaves a policy: a non-finite safety value triggers the filter and certifies
no action (SafetyFilterError in training and deploy alike), a saturated CASE actor stops
the run, and a deployed artifact checks every action it returns."""

import csv

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.config import FilterConfig
from case_rl.agents.case.safety_filter import FilterFns, in_recovery_set, safety_filter
from case_rl.errors import CaseRLError, SafetyFilterError, TrainingDivergedError
from case_rl.training.trainer import Trainer

K, W = jnp.array([1.0, 0.5]), jnp.array([1.0, 1.0])  # test_filter.py's linear system


def _fns(value):
    return FilterFns(dynamics=lambda k, s, a: s + k * a[0], safety_value=value,
                     policy=lambda s: jnp.array([0.5]))


@pytest.mark.parametrize("bad", [jnp.nan, jnp.inf, -jnp.inf])
def test_trigger_counts_a_non_finite_value_as_reaching_eps_safe(bad):
    values = jnp.array([[0.1, bad], [0.2, 0.3]])
    # nan and +inf reach any threshold; -inf alone would not, but the filter then refuses
    # to certify the decision (next test), so it never passes an action either way
    assert bool(in_recovery_set(values, 0.5, "max")) == (not bad == -jnp.inf)
    assert bool(in_recovery_set(jnp.full((2, 2), jnp.nan), 1e9, "mean"))


# the planner's options change the objective the plan descends, never the certificate
PLANNERS = [{}, {"excess_only": True}, {"proximity": 1.0}]


@pytest.mark.parametrize("planner", PLANNERS)
@pytest.mark.parametrize("bad", [jnp.nan, jnp.inf, -jnp.inf])
def test_filter_returns_no_action_on_a_non_finite_safety_value(bad, planner):
    # the critic is finite for s < 1.4 and `bad` beyond: the policy's 0.5 reaches it
    fns = _fns(lambda w, s: jnp.where(s < 1.4, w * s, bad))
    out = safety_filter(jnp.array([0.5]), jnp.asarray(1.0), K, W, fns,
                        FilterConfig(horizon=3, plan_steps=2, **planner), eps_safe=100.0)
    assert not bool(out.certified)
    assert np.all(np.isnan(np.asarray(out.action)))  # nothing to send on by mistake
    calm = safety_filter(jnp.array([0.5]), jnp.asarray(1.0), K, W, _fns(lambda w, s: w * s),
                         FilterConfig(horizon=3, plan_steps=2), eps_safe=100.0)
    assert bool(calm.certified) and float(calm.action[0]) == 0.5  # finite: passes as before


def _overflowing_case_agent():
    """A tiny CASE agent whose safety critic overflows float32 on every input."""
    cfg = CASEConfig().with_overrides(TINY)
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), eps_safe=0.5, cost_limit=0.1)
    first = agent.params.safety.layers[0]
    agent.params = eqx.tree_at(lambda p: p.safety.layers[0].weight, agent.params,
                               jnp.full_like(first.weight, 3e38))
    return agent


def test_case_act_fails_closed_in_training_and_evaluation():
    agent = _overflowing_case_agent()
    obs = np.array([0.3, 0.1, 1.0, 0.0, 0.05, 0.0])
    for explore in (True, False):
        with pytest.raises(SafetyFilterError, match="fails closed") as err:
            agent.act(obs, explore=explore)
        assert isinstance(err.value, CaseRLError)
        assert err.value.policy_action.shape == (2,)
    action, _, info = agent.act(obs, use_filter=False)  # the policy alone has no filter
    assert np.all(np.isfinite(action)) and not info.triggered


def test_deployed_artifact_fails_closed_like_training(tmp_path):
    import hashlib
    import json
    import zipfile

    from case_rl.deploy import load
    from case_rl.experiments.export import FORMAT, exported_act

    agent = _overflowing_case_agent()
    blobs = {"act.jaxexport": exported_act(agent, True),
             "act_policy.jaxexport": exported_act(agent, False)}
    meta = {"format": FORMAT, "task": "quad2d-stab", "obs_dim": 6, "act_dim": 2,
            "action_low": -1.0, "action_high": 1.0, "algo": "case", "eps_safe": 0.5,
            "sha256": {k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}}
    art = tmp_path / "policy.zip"
    with zipfile.ZipFile(art, "w") as z:
        meta_bytes = json.dumps(meta).encode()
        z.writestr("meta.json", meta_bytes)
        z.writestr("meta.json.sha256", hashlib.sha256(meta_bytes).hexdigest())
        for k, v in blobs.items():
            z.writestr(k, v)
    policy = load(art)
    with pytest.raises(SafetyFilterError, match="fails closed"):
        policy.act(np.array([0.3, 0.1, 1.0, 0.0, 0.05, 0.0]))
    action, info = policy.act(np.zeros(6), use_filter=False)
    assert np.all(np.isfinite(action)) and not info["intervened"]


def test_recovery_rl_fails_closed_on_a_non_finite_risk():
    from case_rl.algos import build_agent, default_config
    from case_rl.envs import get_spec

    cfg = default_config("recovery-rl").with_overrides(
        ["actor.hidden_units=16", "critic.hidden_units=16", "model.ensemble_size=2",
         "model.hidden_units=16", "recovery.samples=16", "recovery.elites=4"])
    agent = build_agent(cfg, 6, 2, get_spec("quad2d-stab"))
    qc = agent.sac.params.qc
    agent.sac.params = eqx.tree_at(lambda p: p.qc.layers[0].weight, agent.sac.params,
                                   jnp.full_like(qc.layers[0].weight, 3e38))
    with pytest.raises(SafetyFilterError, match="fails closed"):
        agent.act(np.array([0.3, 0.1, 1.0, 0.0, 0.05, 0.0]), explore=False)


def test_case_stops_on_a_saturated_actor(tmp_path):
    # 1e6 keeps every weight finite but drives the pre-tanh mean past 1e6 within an
    # update: every action at a bound, no gradient left (as sac-lag's check)
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=2000",
                                              "actor.learning_rate=1e6"])
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    with pytest.raises(TrainingDivergedError, match="actor: .*saturated policy"):
        trainer.train()
    assert not (tmp_path / "run" / "final_params.eqx").exists()


class _Decision:
    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def call(self, obs):
        return self.action, self.action, np.bool_(False), np.float32(0.0)


def _policy_returning(action, act_dim=1, low=-1.0, high=1.0):
    from case_rl.deploy import DeployedPolicy

    policy = DeployedPolicy.__new__(DeployedPolicy)
    policy.meta, policy.obs_dim, policy.act_dim = {"task": "t"}, 2, act_dim
    policy.low, policy.high = np.full(act_dim, low), np.full(act_dim, high)
    policy._act = policy._policy = _Decision(action)
    return policy


@pytest.mark.parametrize("action, match", [
    ([5.0], r"outside its box"), ([-1.5], r"outside its box"),
    ([0.0, 0.0, 0.0], r"shape \(3,\), not \(1,\)"), ([[0.2]], r"shape \(1, 1\)")])
def test_deploy_checks_every_action_against_its_shape_and_box(action, match):
    from case_rl.deploy import DeployError

    with pytest.raises(DeployError, match=match):
        _policy_returning(action).act(np.zeros(2))
    with pytest.raises(DeployError, match=match):
        _policy_returning(action).act(np.zeros(2), use_filter=False)
    good, _ = _policy_returning([1.0]).act(np.zeros(2))  # on the bound is inside
    assert good.tolist() == [1.0]


def _fake_finished_run(run_dir, cfg):
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(cfg.to_json())
    with (run_dir / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "env_steps"])
        w.writerow([1, cfg.train.total_steps])
    (run_dir / "final_params.eqx").write_bytes(b"")


def test_sweep_refuses_finished_runs_of_other_settings(tmp_path):
    from case_rl.config import ConfigError
    from case_rl.experiments.sweep import plan

    sets = ["actor.learning_rate=0.001"]
    jobs = plan(["case"], ["quad2d-stab"], [0, 1], 60, tmp_path, sets)
    for run_dir, cfg, _ in jobs:
        _fake_finished_run(run_dir, cfg)
    assert [j[2] for j in plan(["case"], ["quad2d-stab"], [0, 1], 60, tmp_path, sets)] == \
        ["done", "done"]
    # a larger budget extends the runs: not a different setting
    assert [j[2] for j in plan(["case"], ["quad2d-stab"], [0, 1], 90, tmp_path, sets)] == \
        ["new", "new"]
    with pytest.raises(ConfigError, match=r"s0: actor.learning_rate: 0.001 -> 0.01.*s1: "
                       r"actor.learning_rate") as err:
        plan(["case"], ["quad2d-stab"], [0, 1], 60, tmp_path, ["actor.learning_rate=0.01"])
    assert "new --out" in str(err.value)
    with pytest.raises(ConfigError, match="filter.enabled: True -> False"):
        plan(["case"], ["quad2d-stab"], [0], 60, tmp_path, sets + ["filter.enabled=false"])
