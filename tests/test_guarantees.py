"""Guarantees with figures: the decision never returns a non-finite or out-of-box action on
wide random states, and same seed + config give identical runs with the filter acting."""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_run

from case_rl.algos import build_agent, default_config
from case_rl.envs import get_spec
from case_rl.experiments.evaluate import load_agent


def wide_states(n: int, dim: int, seed: int = 0) -> np.ndarray:
    """Half N(0, 10^2), half N(0, 10^12): far outside anything a task produces."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(size=(n // 2, dim)) * 10.0,
                           rng.normal(size=(n - n // 2, dim)) * 1e6]).astype(np.float32)


def _check_batched(decision, states, chunk: int):
    fn = jax.jit(jax.vmap(decision))
    triggered = 0
    for i in range(0, len(states), chunk):
        action, policy_action, trig, _ = fn(jnp.asarray(states[i:i + chunk]))
        action = np.asarray(action)
        assert np.all(np.isfinite(action)), "non-finite action"
        assert np.all(np.abs(action) <= 1.0), f"action outside [-1, 1]: {np.abs(action).max()}"
        assert np.all(np.isfinite(np.asarray(policy_action)))
        triggered += int(np.sum(np.asarray(trig)))
    return triggered


@pytest.mark.parametrize("eps_safe", [None, 0.0])  # the task's threshold; 0: nearly always
def test_case_decision_is_finite_and_in_the_box_on_1e5_wide_states(tiny_runs, eps_safe):
    overrides = [] if eps_safe is None else [f"filter.eps_safe={eps_safe}"]
    agent, _ = load_agent(tiny_runs["case-s0"], overrides)
    states = wide_states(100_000, agent.obs_dim)
    triggered = _check_batched(agent.decision(True), states, chunk=10_000)
    _check_batched(agent.decision(False), states[:20_000], chunk=10_000)
    if eps_safe == 0.0:  # the filter's optimisation itself ran on most states (89 % measured)
        assert triggered > 50_000


def test_decision_counting_termination_is_finite_and_in_the_box(tiny_runs):
    # filter.terminal_value reads the model's termination head in the trigger and eq. (5):
    # the same guarantees hold on that path; eps_safe 0 makes the planner itself run
    agent, _ = load_agent(tiny_runs["case-s0"], ["filter.terminal_value=10",
                                                 "filter.eps_safe=0.0"])
    assert agent.cfg.filter.terminal_value == 10.0
    assert _check_batched(agent.decision(True), wide_states(20_000, agent.obs_dim),
                          chunk=10_000) > 10_000


def test_exported_decision_matches_on_wide_states(tiny_runs, tmp_path):
    from case_rl import deploy
    from case_rl.experiments.export import export_agent

    art = export_agent(tiny_runs["case-s0"], tmp_path / "p.zip", ["filter.eps_safe=0.0"])
    policy = deploy.load(art)
    for obs in wide_states(300, policy.obs_dim, seed=1):
        action, info = policy.act(obs)  # never raises on a finite state of the right shape
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize("algo, sets", [
    ("sac-lag", []), ("td3-pid", []),
    ("recovery-rl", ["recovery.samples=16", "recovery.elites=4", "model.ensemble_size=2",
                     "recovery.eps_risk=0.0"]),
    ("safe-loop", ["planner.samples=16", "planner.min_feasible=4", "model.ensemble_size=2"]),
])
def test_baseline_decisions_are_finite_and_in_the_box(algo, sets):
    cfg = default_config(algo).with_overrides(sets + ["critic.hidden_units=16",
                                                      "actor.hidden_units=16"])
    agent = build_agent(cfg, 6, 2, get_spec("quad2d-stab"))
    # model-based decisions run a planner per state: fewer states, same property
    n = 500 if algo in ("recovery-rl", "safe-loop") else 5_000
    _check_batched(agent.decision(True), wide_states(n, 6), chunk=500)


def _rows(d):
    with (d / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_same_seed_same_run_with_the_filter_acting(tmp_path):
    # the filter may act from the second episode, and with a low threshold it does
    extra = ["filter.warmup_episodes=1", "filter.eps_safe=0.0"]
    a = tiny_run(tmp_path / "a", steps=250, seed=5, extra=extra)
    b = tiny_run(tmp_path / "b", steps=250, seed=5, extra=extra)
    ra, rb = _rows(a), _rows(b)
    assert any(float(r["filter_rate"]) > 0 for r in ra[1:]), "the filter never acted"
    timing = {"wall_time", "time_acting", "time_model", "time_updates", "filter_latency_ms",
              "rss_mb"}  # measurements of the machine, not of the run
    strip = lambda rows: [{k: v for k, v in r.items() if k not in timing} for r in rows]  # noqa: E731
    assert strip(ra) == strip(rb)
