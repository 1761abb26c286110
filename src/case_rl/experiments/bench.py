"""``case-rl bench``: decision latency of the policy + filter and the cost of each update part.

Prints medians over ``--repeats`` calls (this machine is noisy) and ratios to the
≤ 20 ms per filtered decision target. Nothing here is a unit test.
"""

from __future__ import annotations

import time

import jax
import numpy as np
from jax import export

from case_rl.agents.case import CASEAgent
from case_rl.config import CASEConfig
from case_rl.envs import get_spec, make
from case_rl.experiments.export import exported_act
from case_rl.training.replay import ReplayBuffer
from case_rl.training.trainer import run_episode

TARGET_MS = 20.0


def _median_ms(fn, repeats: int) -> tuple[float, float]:
    fn()  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3), float(np.percentile(times, 90) * 1e3)


def run(task: str, repeats: int, overrides: list[str] | None = None) -> list[tuple]:
    cfg = CASEConfig().with_overrides([f"train.task={task}"] + list(overrides or []))
    spec = get_spec(task)
    env = make(task, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    rows = []
    obs, _ = env.reset(seed=0)
    # eps_safe = -inf forces the trigger on every decision: the filter's worst case
    for label, eps in (("decision, filter not triggered", float("inf")),
                       ("decision, filter triggered (eq. 5 solved)", -float("inf"))):
        agent = CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(0), eps, spec.cost_limit)
        med, p90 = _median_ms(lambda: agent.act(obs), repeats)
        rows.append((label, med, p90, med / TARGET_MS if "triggered (" in label else None))
        # the same decision as 'case-rl export' writes it, called as case_rl.deploy does
        fn = export.deserialize(bytearray(exported_act(agent.params, cfg, eps, obs_dim, True)))
        obs32 = np.asarray(obs, np.float32)
        med, p90 = _median_ms(lambda: jax.device_get(fn.call(obs32)), repeats)
        rows.append(("  exported (case_rl.deploy) " + label.split(", ")[1], med, p90,
                     med / TARGET_MS if "triggered (" in label else None))
    nofilter = CASEAgent(cfg.with_overrides(["filter.enabled=false"]), obs_dim, act_dim,
                         jax.random.PRNGKey(0), spec.eps_safe, spec.cost_limit)
    med, p90 = _median_ms(lambda: nofilter.act(obs), repeats)
    rows.append(("decision, policy only (filter.enabled=false)", med, p90, None))

    agent = CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(0), spec.eps_safe,
                      spec.cost_limit)
    buffer = ReplayBuffer(100_000, obs_dim, act_dim, cfg.model.ensemble_size,
                          np.random.default_rng(0))
    while buffer.size < 1000:
        transitions, _ = run_episode(env, agent, seed=buffer.size)
        buffer.add_episode(transitions)
    agent.update(buffer)  # compile
    parts = {"time_model": [], "time_critics": [], "time_actor": []}
    for _ in range(3):
        out = agent.update(buffer)
        for k in parts:
            parts[k].append(out[k])
    per = {"time_model": cfg.model.updates_per_episode,
           "time_critics": cfg.train.updates_per_episode,
           "time_actor": cfg.train.updates_per_episode}
    for k, v in parts.items():
        rows.append((f"update {k[5:]}: one step (of {per[k]} per episode)",
                     float(np.median(v)) / per[k] * 1e3, float(np.max(v)) / per[k] * 1e3, None))
    return rows


def main(args) -> int:
    rows = run(args.task, args.repeats, args.set)
    print(f"case-rl bench  task={args.task}  repeats={args.repeats}  "
          f"backend={jax.default_backend()}  devices={jax.devices()}")
    print(f"{'what':<56} {'median ms':>10} {'p90/max ms':>11} {'÷ 20 ms':>8}")
    for label, med, p90, ratio in rows:
        r = f"{ratio:.2f}" if ratio is not None else ""
        print(f"{label:<56} {med:>10.2f} {p90:>11.2f} {r:>8}")
    return 0
