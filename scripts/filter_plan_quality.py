"""Plan quality against latency of the eq. (5) optimiser, on triggered states of a run.

    python scripts/filter_plan_quality.py RUN_DIR [--states 200] [--save STATES.npz]

1. Explores with the run's agent (policy + filter, as in training) and keeps the states
   where eq. (4) triggered, until ``--states`` of them (or loads them from ``--load``).
2. For each optimiser variant, solves eq. (5) from every kept state (the triggered branch
   forced, the policy's mean action as a_t) and reports the mean objective reached, its
   ratio to the paper's 50 plain gradient steps at lr 0.1, and the median / p90 latency of
   the whole decision (policy, trigger rollout, plan), one jitted call each.

The table in docs/performance.md was made with this script. Timing is wall clock on this
machine: run nothing else beside it.
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.agent import act_step
from case_rl.envs import make
from case_rl.experiments.evaluate import load_agent

PAPER = ["filter.optimizer=sgd", "filter.optimization_steps=50", "filter.learning_rate=0.1"]
VARIANTS = {
    "sgd 50 steps lr 0.1 (paper)": PAPER,
    "sgd 25 steps lr 0.1": ["filter.optimizer=sgd", "filter.optimization_steps=25"],
    "sgd 10 steps lr 0.1": ["filter.optimizer=sgd", "filter.optimization_steps=10"],
    "sgd 10 steps lr 0.5": ["filter.optimizer=sgd", "filter.optimization_steps=10",
                            "filter.learning_rate=0.5"],
    "sgd 10 steps lr 1.0": ["filter.optimizer=sgd", "filter.optimization_steps=10",
                            "filter.learning_rate=1.0"],
    "sgd 5 steps lr 1.0": ["filter.optimizer=sgd", "filter.optimization_steps=5",
                           "filter.learning_rate=1.0"],
    "adam 10 steps lr 0.1": ["filter.optimizer=adam", "filter.optimization_steps=10"],
    "adam 10 steps lr 0.2": ["filter.optimizer=adam", "filter.optimization_steps=10",
                             "filter.learning_rate=0.2"],
    "adam 10 steps lr 0.3": ["filter.optimizer=adam", "filter.optimization_steps=10",
                             "filter.learning_rate=0.3"],
    "adam 5 steps lr 0.3": ["filter.optimizer=adam", "filter.optimization_steps=5",
                            "filter.learning_rate=0.3"],
    "adam 25 steps lr 0.1": ["filter.optimizer=adam", "filter.optimization_steps=25"],
    "search <= 3 iterations, 8 sizes": ["filter.optimizer=search",
                                        "filter.optimization_steps=3"],
    "search <= 5 iterations, 8 sizes": ["filter.optimizer=search",
                                        "filter.optimization_steps=5"],
    "search <= 10 iterations, 8 sizes": ["filter.optimizer=search",
                                         "filter.optimization_steps=10"],
}


def collect_triggered(agent, cfg, n: int, max_episodes: int = 200) -> np.ndarray:
    env = make(cfg.train.task)
    states = []
    for ep in range(max_episodes):
        obs, _ = env.reset(seed=10_000 + ep)
        done = False
        while not done and len(states) < n:
            action, _, result = agent.act(obs, explore=True)
            if bool(result.triggered):
                states.append(np.asarray(obs, np.float32))
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        if len(states) >= n:
            break
    if len(states) < n:
        raise SystemExit(f"only {len(states)} triggered states in {max_episodes} episodes")
    return np.stack(states)


def evaluate(agent, cfg, states: np.ndarray, overrides: list[str]):
    cfg_v = cfg.with_overrides(overrides)
    key = jax.random.PRNGKey(0)

    @eqx.filter_jit
    def decide(params, obs):
        result, _ = act_step(params, obs, key, cfg_v, -jnp.inf, False, True)
        return result.plan_objective, result.base_objective

    jax.block_until_ready(decide(agent.params, jnp.asarray(states[0])))  # compile
    objectives, base, times = [], [], []
    for s in states:
        s = jnp.asarray(s)
        t0 = time.perf_counter()
        obj, b = jax.block_until_ready(decide(agent.params, s))
        times.append(time.perf_counter() - t0)
        objectives.append(float(obj))
        base.append(float(b))
    return np.asarray(objectives), np.asarray(base), np.asarray(times) * 1e3


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--states", type=int, default=200)
    p.add_argument("--save", help="write the triggered states here (.npz)")
    p.add_argument("--load", help="use these triggered states (.npz) instead of exploring")
    p.add_argument("--repeats", type=int, default=2, help="interleaved timing passes")
    args = p.parse_args()
    agent, cfg = load_agent(args.run_dir)
    if args.load:
        states = np.load(args.load)["states"]
    else:
        states = collect_triggered(agent, cfg, args.states)
    if args.save:
        np.savez(args.save, states=states)
    print(f"{len(states)} triggered states from {args.run_dir} ({cfg.train.task}); "
          f"backend {jax.default_backend()}")
    results = {name: [] for name in VARIANTS}
    for _ in range(args.repeats):  # interleaved: each variant sees the same machine load
        for name, overrides in VARIANTS.items():
            results[name].append(evaluate(agent, cfg, states, overrides))
    ref = results["sgd 50 steps lr 0.1 (paper)"][0][0].mean()
    base = results["sgd 50 steps lr 0.1 (paper)"][0][1].mean()
    print(f"mean eq. (5) objective of the policy's own rollout (no plan): {base:.4f}")
    print("| variant | mean eq. (5) objective | ÷ paper | median ms | p90 ms |")
    print("|---|---|---|---|---|")
    for name, runs in results.items():
        obj = runs[0][0].mean()
        times = np.concatenate([r[2] for r in runs])
        print(f"| {name} | {obj:.4f} | {obj / ref:.3f} | {np.median(times):.2f} | "
              f"{np.percentile(times, 90):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
