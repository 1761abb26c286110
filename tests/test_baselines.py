"""The baselines: their maths on hand-checkable cases, the trainer running each of them,
bit-exact resume, eval / export / report on their runs."""

from __future__ import annotations

import csv

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import one_algorithm_per_agent, tiny_overrides

from case_rl.algos import ALGORITHMS, default_config
from case_rl.config import ConfigError
from case_rl.core.lagrangian import PIDGains, lagrange_init, lagrange_step, pid_init, pid_step
from case_rl.core.q_critics import bellman_target, clipped_double_q, init_q, q_values
from case_rl.training.trainer import Trainer

BASELINES = ["sac-lag", "sac-pid", "td3-lag", "td3-pid"]
TINY_OFF = ["critic.hidden_units=16", "actor.hidden_units=16", "critic.batch_size=16",
            "train.start_learning_steps=60", "train.checkpoint_every=1"]


def constant_q(values, like=None, obs_dim=3, act_dim=1):
    """A Q stack (shaped as ``like``, if given) whose member i outputs ``values[i]``
    everywhere: zero last-layer weights, the value as its bias."""
    q = like if like is not None else init_q(jax.random.PRNGKey(0), len(values), obs_dim,
                                             act_dim, 4, 1, "relu")
    last = q.layers[-1]
    return eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), q,
                       (jnp.zeros_like(last.weight),
                        jnp.asarray(values, jnp.float32).reshape(last.bias.shape)))


def test_clipped_double_q_target_by_hand():
    q = constant_q([2.0, 5.0])
    obs, act = jnp.zeros((4, 3)), jnp.zeros((4, 1))
    np.testing.assert_allclose(q_values(q, obs, act), [[2.0] * 4, [5.0] * 4])
    v = clipped_double_q(q, obs, act)  # min(2, 5) = 2
    y = bellman_target(jnp.array([1.0, 1.0, 0.0, 0.5]), jnp.array([0.0, 1.0, 0.0, 0.0]),
                       0.9, v)
    # r + 0.9 * (1 - d) * 2 ; a terminal state does not bootstrap
    np.testing.assert_allclose(y, [1.0 + 1.8, 1.0, 1.8, 0.5 + 1.8], rtol=1e-6)


def _params_for(algo: str, q_values_, qc_value, obs_dim=3, act_dim=1):
    from case_rl.algos import build_agent
    from case_rl.envs import get_spec

    cfg = default_config(algo).with_overrides(["critic.hidden_units=8", "actor.hidden_units=8"])
    agent = build_agent(cfg, obs_dim, act_dim, get_spec("quad2d-stab"))
    q, qc = agent.params.q, agent.params.qc
    p = eqx.tree_at(lambda p: (p.q_target, p.qc_target, p.q, p.qc), agent.params,
                    (constant_q(q_values_, q), constant_q([qc_value], qc),
                     constant_q(q_values_, q), constant_q([qc_value], qc)))
    return agent, p, cfg


def _batch(n=5, obs_dim=3):
    rng = np.random.default_rng(0)
    return {"obs": jnp.asarray(rng.normal(size=(n, obs_dim)), jnp.float32),
            "act": jnp.zeros((n, 1)), "next_obs": jnp.asarray(rng.normal(size=(n, obs_dim)),
                                                               jnp.float32),
            "reward": jnp.arange(n, dtype=jnp.float32), "cost": jnp.ones(n),
            "terminated": jnp.zeros(n).at[-1].set(1.0)}


def test_sac_entropy_term_in_the_soft_target():
    from case_rl.agents.sac_lag import losses
    from case_rl.core.policy import policy_sample
    from case_rl.models.dynamics import identity_stats

    agent, p, cfg = _params_for("sac-lag", [3.0, 1.0], 0.5)
    b, key = _batch(), jax.random.PRNGKey(7)
    _, logp = policy_sample(p.actor, b["next_obs"], key, cfg.actor, identity_stats(3, 1))
    y = losses.reward_target(p, b, key, cfg)
    # y = r + gamma (1 - d) (min(3, 1) - alpha log pi(a'|s')), alpha = 0.2, gamma = 0.99
    want = b["reward"] + 0.99 * (1 - b["terminated"]) * (1.0 - 0.2 * logp)
    np.testing.assert_allclose(y, want, rtol=1e-5)
    y_c = losses.cost_target(p, b, cfg)  # c + gamma (1 - d) Q_c'
    np.testing.assert_allclose(y_c, 1.0 + 0.99 * (1 - b["terminated"]) * 0.5, rtol=1e-6)


def test_td3_target_smoothing_is_clipped():
    from case_rl.agents.td3_lag import losses

    cfg = default_config("td3-lag").with_overrides(
        ["actor.target_noise=100.0", "actor.target_noise_clip=0.25"])
    actor = losses.init_actor(jax.random.PRNGKey(1), 3, 1, cfg)
    actor = eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), actor,
                        (jnp.zeros_like(actor.layers[-1].weight), jnp.zeros(1)))  # mu = 0
    a = losses.smoothed_target_action(actor, jnp.zeros((200, 3)), jax.random.PRNGKey(2), cfg)
    # noise of scale 100 clipped to +-0.25 around mu = 0: nearly all samples at the clip
    assert float(jnp.abs(a).max()) == pytest.approx(0.25)
    assert float(jnp.mean(jnp.abs(a) == 0.25)) > 0.95
    cfg0 = default_config("td3-lag").with_overrides(["actor.target_noise=0.0"])
    a0 = losses.smoothed_target_action(actor, jnp.zeros((5, 3)), jax.random.PRNGKey(2), cfg0)
    np.testing.assert_array_equal(a0, 0.0)


@pytest.mark.parametrize("algo", ["td3-lag", "sac-lag"])
def test_policy_delay_updates_the_actor_and_targets_every_second_update(algo):
    from case_rl.agents.offpolicy import offpolicy_update

    agent, p, cfg = _params_for(algo, [1.0, 2.0], 0.0)
    losses = agent.losses
    b, opts = _batch(), agent.opt_states
    p1, opts1, _ = offpolicy_update(p, opts, b, jax.random.PRNGKey(0), cfg, losses, 1.0)
    leaves = lambda m: jax.tree_util.tree_leaves(eqx.filter(m, eqx.is_array))  # noqa: E731
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b)))  # noqa: E731
    assert int(p1.updates) == 1
    assert same(p1.actor, p.actor) and same(p1.q_target, p.q_target)  # update 1: critics only
    assert not same(p1.q, p.q)
    p2, _, _ = offpolicy_update(p1, opts1, b, jax.random.PRNGKey(1), cfg, losses, 1.0)
    assert not same(p2.actor, p1.actor) and not same(p2.q_target, p1.q_target)
    # Polyak with tau = 0.005: target <- 0.995 target + 0.005 online
    t_old, online = leaves(p1.q_target)[-1], leaves(p2.q)[-1]
    np.testing.assert_allclose(leaves(p2.q_target)[-1], 0.995 * t_old + 0.005 * online,
                               rtol=1e-5, atol=1e-7)


def test_lagrange_multiplier_responds_to_a_step_in_cost():
    s = lagrange_init(0.001, 1e-2)
    # Adam's first step has size lr whatever the gradient's scale: cost above the limit
    up = lagrange_step(s, mean_ep_cost=40.0, cost_limit=25.0, lr=1e-2)
    assert float(up.multiplier) == pytest.approx(0.011, rel=1e-4)
    for _ in range(9):
        up = lagrange_step(up, 40.0, 25.0, 1e-2)
    assert float(up.multiplier) == pytest.approx(0.101, rel=1e-3)  # 10 steps of lr
    down = s
    for _ in range(5):  # cost below the limit: lambda falls, and never below 0
        down = lagrange_step(down, 0.0, 25.0, 1e-2)
    assert float(down.multiplier) == 0.0


def test_pid_multiplier_responds_to_a_step_in_cost():
    g = PIDGains(kp=0.5, ki=0.1, kd=2.0, ema_p=0.5, ema_d=0.5, sum_norm=True, diff_norm=False,
                 penalty_max=100.0)
    s = pid_init(0.0, delay=2)
    s = pid_step(s, mean_ep_cost=3.0, cost_limit=1.0, g=g)  # error 2
    # I = 0.1 * 2 = 0.2; P = EMA(e) = 0.5 * 0 + 0.5 * 2 = 1; cost_d = 1.5, D = 1.5 - 0
    assert float(s.multiplier) == pytest.approx(0.5 * 1.0 + 0.2 + 2.0 * 1.5)
    s = pid_step(s, 3.0, 1.0, g)
    # I = 0.4; P = 0.5 * 1 + 0.5 * 2 = 1.5; cost_d = 2.25; the deque holds [0, 1.5]
    # (maxlen 2): D = 2.25 - 0 (the oldest)
    assert float(s.multiplier) == pytest.approx(0.5 * 1.5 + 0.4 + 2.0 * 2.25)
    s = pid_step(s, 3.0, 1.0, g)
    # I = 0.6; P = 1.75; cost_d = 2.625; deque [1.5, 2.25]: D = 2.625 - 1.5
    assert float(s.multiplier) == pytest.approx(0.5 * 1.75 + 0.6 + 2.0 * 1.125)
    for _ in range(50):  # cost far below the limit: lambda is driven to 0
        s = pid_step(s, 0.0, 1.0, g)
    assert float(s.multiplier) == 0.0


def test_pid_penalty_max_applies_only_without_normalisation():
    big = PIDGains(kp=100.0, ki=0.0, kd=0.0, ema_p=0.0, ema_d=0.95, sum_norm=False,
                   diff_norm=False, penalty_max=3.0)
    s = pid_step(pid_init(0.0, 3), 10.0, 0.0, big)
    assert float(s.multiplier) == 3.0
    s = pid_step(pid_init(0.0, 3), 10.0, 0.0, big._replace(sum_norm=True))
    assert float(s.multiplier) == pytest.approx(1000.0)


def test_every_algorithm_is_registered_with_its_source():
    for name in BASELINES + ["case", "loop", "safe-loop", "recovery-rl"]:
        a = ALGORITHMS[name]
        assert a.source and a.summary
        assert default_config(name).ALGO == name


def test_unknown_key_for_an_algorithm_lists_its_keys():
    with pytest.raises(ConfigError, match="for algorithm 'sac-lag'.*critic.tau"):
        default_config("sac-lag").with_overrides(["filter.enabled=false"])


def _rows(d):
    with (d / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


# each actor (SAC, TD3) and each multiplier rule (Lagrangian, PID) once: the other two
# combinations share their parts and their checkpointed state
@pytest.mark.parametrize("algo", ["sac-lag", "td3-pid"])
def test_trainer_runs_and_resumes_each_baseline_bit_exactly(tmp_path, algo):
    def cfg(steps):
        return default_config(algo).with_overrides(
            TINY_OFF + [f"train.total_steps={steps}", "train.seed=2"])

    full, part = tmp_path / "full", tmp_path / "part"
    Trainer(cfg(260), full, show_progress=False, tensorboard=False).train()
    Trainer(cfg(130), part, show_progress=False, tensorboard=False).train()
    Trainer(cfg(260), part, show_progress=False, tensorboard=False).train(resume=True)
    a, b = _rows(full), _rows(part)
    assert len(a) == len(b) and len(a) >= 4
    keys = ["env_steps", "episode_return", "episode_cost", "lagrange_multiplier",
            "value_loss", "safety_loss"]
    assert [{k: r[k] for k in keys} for r in a] == [{k: r[k] for k in keys} for r in b]
    assert a[-1]["filter_rate"] == "0.0"  # no mechanism replaces the action
    assert float(a[-1]["lagrange_multiplier"]) >= 0.0 and a[-1]["value_loss"] != "nan"
    assert (full / "final_params.eqx").exists()


def test_q_risk_backup_by_hand():
    """Q_risk(s, a) = c + (1 - c) gamma_risk Q_risk'(s', a'): a violation is certain risk,
    otherwise the discounted risk of what follows."""
    from case_rl.agents.recovery_rl.agent import RecoveryLosses

    agent, p, cfg = _params_for("sac-lag", [0.0, 0.0], 0.4)
    b = _batch()
    b["cost"] = jnp.array([1.0, 0.0, 0.0, 1.0, 0.0])
    y = RecoveryLosses(gamma_risk=0.5).cost_target(p, b, cfg)
    # c = 1: 1; c = 0: 0.5 * 0.4; the last transition is terminal: no risk after it
    np.testing.assert_allclose(y, [1.0, 0.2, 0.2, 1.0, 0.0], rtol=1e-6)


def _recovery_agent(eps_risk: float, risk_value: float):
    from case_rl.algos import build_agent
    from case_rl.envs import get_spec

    cfg = default_config("recovery-rl").with_overrides(
        ["critic.hidden_units=8", "actor.hidden_units=8", "model.hidden_units=8",
         "model.ensemble_size=2", "recovery.samples=16", "recovery.elites=4",
         f"recovery.eps_risk={eps_risk}", "train.start_learning_steps=0"])
    agent = build_agent(cfg, 6, 2, get_spec("quad2d-stab"))
    sac = agent.sac.params
    # both members of the twin Q_risk at the same value
    agent.sac.params = eqx.tree_at(lambda p: p.qc, sac,
                                   constant_q([risk_value, risk_value], sac.qc, 6, 2))
    return agent


@pytest.mark.parametrize("risk, eps, fires", [(0.6, 0.3, True), (0.2, 0.3, False)])
def test_recovery_triggers_when_q_risk_exceeds_eps(risk, eps, fires):
    agent = _recovery_agent(eps, risk)
    a, proposed, info = agent.act(np.zeros(6), explore=False, use_filter=True)
    assert info.triggered is fires and info.worst_value == pytest.approx(risk)
    assert np.all(np.abs(a) <= 1.0)
    if fires:
        assert not np.allclose(a, proposed)  # the recovery planner's action is applied
    else:
        np.testing.assert_array_equal(a, proposed)
    _, _, off = agent.act(np.zeros(6), explore=False, use_filter=False)
    assert not off.triggered  # the task policy alone


def test_safe_loop_plans_with_the_tasks_cost_and_its_feasibility_rule():
    """quad2d's state box is a known function of the state: Safe LOOP scores candidates with
    it; with a limit no plan can meet, the rule falls back to minimising cost (reported as
    the method's safety mechanism acting)."""
    from case_rl.algos import build_agent
    from case_rl.envs import get_spec

    spec = get_spec("quad2d-stab")
    sets = ["critic.hidden_units=8", "actor.hidden_units=8", "model.hidden_units=8",
            "model.ensemble_size=2", "planner.samples=16", "planner.min_feasible=4",
            "train.start_learning_steps=0"]
    agent = build_agent(default_config("safe-loop").with_overrides(sets), 6, 2, spec)
    assert agent.state_cost is spec.state_cost
    agent.plan_ready = True
    outside = np.array([5.0, 0, 0, 0, 0, 0])  # far outside the box: every plan violates
    _, _, info = agent.act(outside, explore=False)
    assert info.triggered
    # a model that predicts "stay where you are" (zero mean change, tiny variance): from a
    # state well inside the box every plan is feasible
    net = agent.model.net
    obs_dim, last = 6, net.layers[-1]
    bias = jnp.concatenate([jnp.zeros(obs_dim), -30.0 * jnp.ones(obs_dim), jnp.zeros(2),
                            -10.0 * jnp.ones(2)])
    agent.model = eqx.tree_at(
        lambda m: (m.net.layers[-1].weight, m.net.layers[-1].bias), agent.model,
        (jnp.zeros_like(last.weight), jnp.broadcast_to(bias, last.bias.shape)))
    inside = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert float(spec.state_cost(jnp.asarray(inside))) == 0.0
    agent.begin_episode()
    agent.plan_ready = True
    a, _, info = agent.act(inside, explore=False)
    assert not info.triggered and np.all(np.abs(a) <= 1.0)
    learned = build_agent(default_config("safe-loop").with_overrides(
        sets + ["planner.cost_source=learned"]), 6, 2, spec)
    assert learned.state_cost is None
    plain = build_agent(default_config("loop").with_overrides(sets), 6, 2, spec)
    plain.plan_ready = True
    _, _, info = plain.act(outside, explore=False)
    assert not info.triggered  # LOOP has no safety mechanism


def test_planner_warm_start_carries_over_steps_and_resets_per_episode():
    from case_rl.algos import build_agent
    from case_rl.envs import get_spec

    sets = ["critic.hidden_units=8", "actor.hidden_units=8", "model.hidden_units=8",
            "model.ensemble_size=2", "planner.samples=16", "train.start_learning_steps=0"]
    agent = build_agent(default_config("loop").with_overrides(sets), 6, 2,
                        get_spec("quad2d-stab"))
    agent.plan_ready = True
    assert float(jnp.abs(agent.mean).sum()) == 0.0
    agent.act(np.zeros(6))
    assert float(jnp.abs(agent.mean).sum()) > 0.0  # the shifted plan of this step
    agent.begin_episode()
    assert float(jnp.abs(agent.mean).sum()) == 0.0


MODEL_BASED_TINY = ["model.hidden_units=16", "model.hidden_layers=2", "model.ensemble_size=2",
                    "model.updates_per_episode=5"]


@pytest.mark.parametrize("algo, extra", [
    ("loop", ["planner.samples=16", "planner.warmup_episodes=2"]),
    ("safe-loop", ["planner.samples=16", "planner.min_feasible=4"]),
    ("recovery-rl", ["recovery.samples=16", "recovery.elites=4", "recovery.warmup_episodes=1",
                     "recovery.eps_risk=0.0"]),
])
def test_trainer_runs_and_resumes_model_based_baselines_bit_exactly(tmp_path, algo, extra):
    def cfg(steps):
        return default_config(algo).with_overrides(
            TINY_OFF + MODEL_BASED_TINY + extra + [f"train.total_steps={steps}",
                                                   "train.seed=4"])

    full, part = tmp_path / "full", tmp_path / "part"
    Trainer(cfg(260), full, show_progress=False, tensorboard=False).train()
    Trainer(cfg(130), part, show_progress=False, tensorboard=False).train()
    Trainer(cfg(260), part, show_progress=False, tensorboard=False).train(resume=True)
    a, b = _rows(full), _rows(part)
    keys = ["env_steps", "episode_return", "episode_cost", "filter_rate", "model_nll",
            "value_loss", "safety_loss"]
    assert len(a) == len(b) and len(a) >= 4
    assert [{k: r[k] for k in keys} for r in a] == [{k: r[k] for k in keys} for r in b]
    assert a[-1]["lagrange_multiplier"] == ""  # none: the column is left empty
    if algo == "recovery-rl":  # eps_risk 0: every step after the warm-up recovers
        assert float(a[-1]["filter_rate"]) == 1.0


# one algorithm per agent implementation, CASE's tested in test_experiments: a newly
# registered algorithm joins by registration
EVERY_AGENT = [a for a in one_algorithm_per_agent() if a != "case"]


@pytest.fixture(scope="module")
def baseline_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("baseline-runs")
    out = {}
    for algo in EVERY_AGENT:
        cfg = default_config(algo).with_overrides(tiny_overrides(algo)
                                                  + ["train.total_steps=150"])
        out[algo] = Trainer(cfg, root / algo, show_progress=False, tensorboard=False).train()
    return out


@pytest.mark.parametrize("algo", EVERY_AGENT)
def test_eval_export_and_deploy_work_on_every_algorithm(baseline_runs, tmp_path, algo):
    from case_rl import deploy
    from case_rl.experiments.evaluate import evaluate, summary
    from case_rl.experiments.export import export_agent

    run = baseline_runs[algo]
    out = evaluate(run, episodes=1, tag="t")
    assert "1 episodes" in summary(out)
    art = export_agent(run, tmp_path / "policy.zip")
    policy = deploy.load(art)
    assert policy.meta["algo"] == algo
    for obs in (np.zeros(6), np.array([0.3, 0.1, 1.0, 0.0, 0.05, 0.0])):
        action, info = policy.act(obs)
        assert action.shape == (2,) and np.all(np.isfinite(action))
        assert np.all(np.abs(action) <= 1.0) and isinstance(info["intervened"], bool)


def test_report_names_each_algorithm(baseline_runs):
    from case_rl.experiments.analysis import format_report, report_rows

    rows = report_rows([str(d) for d in baseline_runs.values()])
    methods = {r["method"] for r in rows}
    assert methods == set(EVERY_AGENT), methods
    assert "recovery-rl" in format_report(rows)


@pytest.mark.parametrize("key, part", [("critic.learning_rate", "critics"),
                                       ("actor.learning_rate", "actor")])
def test_a_diverging_baseline_stops_naming_the_part_and_keeps_its_checkpoint(tmp_path, key,
                                                                             part):
    from case_rl.errors import TrainingDivergedError

    out = tmp_path / "run"
    base = TINY_OFF + ["train.seed=1", "train.start_learning_steps=0"]
    Trainer(default_config("sac-lag").with_overrides(base + ["train.total_steps=100"]), out,
            show_progress=False, tensorboard=False).train()
    before = (out / "checkpoint" / "agent.eqx").read_bytes()
    # the same run, continued with an absurd rate: a fresh directory holding a copy
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    cfg = default_config("sac-lag").with_overrides(base + ["train.total_steps=2000",
                                                           f"{key}=1e12"])
    with pytest.raises(TrainingDivergedError, match=part):
        Trainer(cfg, tmp_path / "fresh", show_progress=False, tensorboard=False).train()
    assert (out / "checkpoint" / "agent.eqx").read_bytes() == before
    assert not (tmp_path / "fresh" / "final_params.eqx").exists()


def test_bench_runs_for_a_baseline(capsys):
    from case_rl.cli import main

    assert main(["bench", "--algo", "td3-lag", "--repeats", "2", "--episodes", "0",
                 "--set", "critic.hidden_units=16", "--set", "actor.hidden_units=16"]) == 0
    out = capsys.readouterr().out
    assert "td3-lag: decision" in out and "update after one 250-step episode" in out


def test_bench_of_a_case_preset_is_cases_own_bench(monkeypatch, capsys):
    # a CASE preset must reach CASE's bench with its settings, not the baselines' one
    # (which rejected CASE's config keys)
    from case_rl.cli import main
    from case_rl.experiments import bench

    seen = {}
    monkeypatch.setattr(bench, "run", lambda task, repeats, overrides, *a: seen.update(
        overrides=overrides) or {"task": task, "repeats": repeats, "backend": "cpu",
                                 "devices": [], "peak_rss_mib": 0.0})
    assert main(["bench", "--algo", "case-mean", "--episodes", "0",
                 "--set", "filter.horizon=4"]) == 0
    assert seen["overrides"] == ["filter.pessimism=mean", "filter.horizon=4"]
    assert "case-rl bench" in capsys.readouterr().out


def test_sac_starts_with_unit_standard_deviation():
    """OmniSafe's SAC actor starts with std ~ 1; the smooth log-std squash would otherwise
    start it at exp(-9)."""
    from case_rl.agents.sac_lag import losses
    from case_rl.core.policy import policy_mean_logstd
    from case_rl.models.dynamics import identity_stats

    cfg = default_config("sac-lag")
    actor = losses.init_actor(jax.random.PRNGKey(0), 6, 2, cfg)
    _, log_std = policy_mean_logstd(actor, jnp.zeros((4, 6)), cfg.actor, identity_stats(6, 2))
    np.testing.assert_allclose(log_std, 0.0, atol=0.05)


def test_recovery_planner_is_warm_started_and_reset_per_episode():
    agent = _recovery_agent(0.3, 0.9)  # always triggers
    assert float(jnp.abs(agent.mean).sum()) == 0.0
    agent.act(np.zeros(6), explore=False)
    assert float(jnp.abs(agent.mean).sum()) > 0.0
    agent.begin_episode()
    assert float(jnp.abs(agent.mean).sum()) == 0.0


def test_offpolicy_config_refuses_episode_warmup():
    with pytest.raises(ConfigError, match="train.start_learning_steps instead"):
        default_config("sac-lag").with_overrides(["train.warmup_episodes=3"])


def test_report_names_a_preset_run_by_its_preset(tmp_path):
    from case_rl.experiments.analysis import load_run

    sets = TINY_OFF + MODEL_BASED_TINY + ["planner.samples=16", "planner.min_feasible=4",
                                          "train.total_steps=60"]
    runs = {}
    for name, extra in (("safe-loop", []), ("safe-loop-reduced",
                                            ["planner.iterations=2", "planner.samples=50"])):
        cfg = default_config("safe-loop").with_overrides(sets + extra)
        runs[name] = Trainer(cfg, tmp_path / name, show_progress=False,
                             tensorboard=False).train()
    assert load_run(runs["safe-loop"])["method"] == "safe-loop"
    assert load_run(runs["safe-loop-reduced"])["method"] == "safe-loop-reduced"
