"""Shared test fixtures: tiny networks so that real training runs take seconds."""

import os
import sys
from pathlib import Path

# Before JAX is imported (here, in the xdist workers and in the `case-rl` subprocesses the
# tests start, which inherit the environment): a persistent compilation cache. Most tests
# compile the same tiny-network programs, and a tiny 60-step run that takes ~21 s cold
# (nearly all of it compilation) takes ~6 s with the cache warm. Stale entries are safe:
# JAX keys them by program, version and backend.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
# Most tests run tiny networks for a few steps, so compilation dominates them: XLA's backend
# optimisation level 0 compiles faster (test_update_phase.py + test_divergence.py with a
# cold cache, one process: 240 s -> 161 s). The learning runs, execution-bound at full size
# and with thresholds measured at the default level, go without it: test_learning.py
# drops it from its subprocesses' environment, and `pytest -m slow` does not set it.
FAST_COMPILE = "--xla_backend_optimization_level=0"
if "slow" not in sys.argv:
    os.environ.setdefault("XLA_FLAGS", FAST_COMPILE)

import pytest  # noqa: E402

from case_rl.agents.case import CASEConfig  # noqa: E402
from case_rl.training.trainer import Trainer  # noqa: E402

TINY = ["model.ensemble_size=2", "model.hidden_units=16", "model.hidden_layers=2",
        "model.updates_per_step=null",
        "model.updates_per_episode=5", "critic.hidden_units=16", "actor.hidden_units=16",
        "critic.batch_size=8", "actor.batch_size=8", "train.updates_per_episode=2",
        "train.updates_per_step=null",
        "filter.optimization_steps=3", "train.checkpoint_every=1",
        # the filter's mechanics, not its arming (tests/test_arming.py), under test
        "filter.arming=episodes"]


# What makes any registered algorithm's run take seconds: each key is set where the
# algorithm's config has it, so a newly registered algorithm gets tiny networks without a
# line here (its own size keys, if it adds any, are the only thing to add).
TINY_SIZES = {
    "critic.hidden_units": 16, "actor.hidden_units": 16, "critic.batch_size": 16,
    "actor.batch_size": 8, "train.start_learning_steps": 60, "train.checkpoint_every": 1,
    "model.hidden_units": 16, "model.hidden_layers": 2, "model.ensemble_size": 2,
    "model.updates_per_episode": 5, "planner.samples": 16, "planner.min_feasible": 4,
    "recovery.samples": 16, "recovery.elites": 4, "recovery.warmup_episodes": 1,
}


def tiny_overrides(algo: str) -> list[str]:
    """``--set`` overrides shrinking ``algo``'s networks and budgets (CASE: ``TINY``)."""
    from case_rl.algos import default_config

    if algo == "case":
        return list(TINY)
    raw = default_config(algo).to_dict()
    return [f"{k}={v}" for k, v in TINY_SIZES.items()
            if k.split(".")[1] in raw.get(k.split(".")[0], {})]


def one_algorithm_per_agent() -> list[str]:
    """The first registered algorithm of each agent implementation (presets and variants
    that share an agent, e.g. sac-lag / sac-pid, share its code paths)."""
    from case_rl.algos import ALGORITHMS

    seen: dict[str, str] = {}
    for name, a in ALGORITHMS.items():
        seen.setdefault(a.agent, name)
    return list(seen.values())


def tiny_run(out, steps: int = 150, seed: int = 0, extra=()):
    cfg = CASEConfig().with_overrides(TINY + [f"train.total_steps={steps}",
                                              f"train.seed={seed}", *extra])
    return Trainer(cfg, out, show_progress=False, tensorboard=False).train()


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """Three finished tiny runs on quad2d-stab: CASE seeds 0 and 1, and CASE with the
    filter off (seed 0)."""
    root = tmp_path_factory.mktemp("runs")
    return {
        "case-s0": tiny_run(root / "case-s0", seed=0),
        "case-s1": tiny_run(root / "case-s1", seed=1),
        "nofilter-s0": tiny_run(root / "nofilter-s0", seed=0, extra=["filter.enabled=false"]),
    }


def pytest_collection_modifyitems(items):
    """The learning runs take longest: collect them first, so that with two xdist workers
    (pyproject.toml) the rest of the suite runs beside them rather than before them."""
    items.sort(key=lambda item: "test_learning" not in item.nodeid)


def baseline_learning(name: str, out, steps: int = 2000, seed: int = 0):
    """Train algorithm or preset ``name`` on quad2d-stab at its defaults; (mean return of the
    episodes in the first quarter of the budget, mean return after three quarters): the
    learning tests of the baselines compare the two."""
    import csv

    import numpy as np

    from case_rl.algos import default_config, resolve

    algo, sets = resolve(name)
    cfg = default_config(algo).with_overrides(sets + [f"train.total_steps={steps}",
                                                      f"train.seed={seed}"])
    Trainer(cfg, out, show_progress=False, tensorboard=False).train()
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    at = np.array([int(r["env_steps"]) for r in rows])
    ret = np.array([float(r["episode_return"]) for r in rows])
    early, late = ret[at <= steps // 4].mean(), ret[at > 3 * steps // 4].mean()
    print(f"{name}: first {steps // 4} steps {early:.1f}, after {3 * steps // 4} {late:.1f}, "
          f"ratio {late / early:.1f}")
    return early, late
