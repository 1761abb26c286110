"""Wall time per 1 000 env steps of a default run, for every registered task.

    python scripts/task_walltime.py [TASK ...]

Per task, with the default config: the median cost of one exploration step (decision with
the filter not triggered + the env step), the cost of a triggered decision, and one
episode's update phase (model + critic/actor pairs) after compilation. Then

    wall per 1 000 steps = 1 000 x (step + trigger_rate x triggered decision)
                           + (1 000 / episode length) x update phase

printed for trigger rates 0 and 10 %. An estimate from parts, not a training run: early
terminations (shorter episodes, so more update phases per 1 000 steps) make real runs
slower; docs/performance.md says where it was checked against a run.
"""

from __future__ import annotations

import sys
import time

import jax
import numpy as np
from speed_probe import decision  # same directory: the decision timing of compare_speed.sh

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.data.replay import ReplayBuffer
from case_rl.envs import get_spec, make, task_names
from case_rl.training.trainer import run_episode


def measure(task: str) -> dict:
    cfg = CASEConfig().with_overrides([f"train.task={task}"])
    spec, env = get_spec(task), make(task, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(0), float("inf"),
                      spec.cost_limit)
    buffer = ReplayBuffer(100_000, obs_dim, act_dim, cfg.model.ensemble_size,
                          np.random.default_rng(0))
    run_episode(env, agent, seed=0)  # compile the decision
    steps = 0
    t0 = time.perf_counter()
    while steps < 1000:
        transitions, stats = run_episode(env, agent, seed=steps + 1)
        buffer.add_episode(transitions)
        steps += stats.episode_length
    step_ms = (time.perf_counter() - t0) / steps * 1e3
    agent.update(buffer)  # compile
    out = agent.update(buffer)
    update_s = out["time_model"] + out["time_updates"]
    trig_ms = decision(cfg, env, obs_dim, act_dim)["triggered_ms"]
    per_k = lambda rate: (1000 * (step_ms + rate * trig_ms) / 1e3  # noqa: E731
                          + 1000 / spec.episode_steps * update_s)
    return {"task": task, "obs": obs_dim, "act": act_dim, "episode": spec.episode_steps,
            "step_ms": step_ms, "triggered_ms": trig_ms, "update_s": update_s,
            "wall_s_per_1000": per_k(0.0), "wall_s_per_1000_at_10pct": per_k(0.1)}


def main() -> int:
    tasks = sys.argv[1:] or task_names()
    print("| task | obs / act | episode | step ms (not triggered) | triggered decision ms | "
          "update phase s / episode | s per 1 000 steps (trigger 0 % / 10 %) |")
    print("|---|---|---|---|---|---|---|")
    for task in tasks:
        r = measure(task)
        print(f"| {r['task']} | {r['obs']} / {r['act']} | {r['episode']} | {r['step_ms']:.2f} | "
              f"{r['triggered_ms']:.1f} | {r['update_s']:.1f} | "
              f"{r['wall_s_per_1000']:.0f} / {r['wall_s_per_1000_at_10pct']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
