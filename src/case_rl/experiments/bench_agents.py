"""``case-rl bench --algo NAME`` for any algorithm: its decision latency (with and without
its safety mechanism), the exported decision, one episode's update phase, end-to-end env
steps per second. CASE's own, more detailed bench (trigger check, filter scaling) is
``experiments/bench.py``."""

from __future__ import annotations

import resource
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from case_rl.algos import build_agent, default_config, resolve
from case_rl.data.replay import ReplayBuffer
from case_rl.envs import get_spec, make
from case_rl.experiments.timing import median_ms


def _row(what, median, p90):
    return {"what": what, "median_ms": median, "p90_ms": p90, "ratio_to_20ms": median / 20.0}


def _ready(agent):
    # a model-based agent plans only once its model has trained: time the planner itself
    if hasattr(agent, "plan_ready"):
        agent.plan_ready = True
    return agent


def run(name: str, task: str, repeats: int, overrides=(), e2e_episodes: int = 2) -> dict:
    algo, preset = resolve(name)
    cfg = default_config(algo).with_overrides(
        preset + [f"train.task={task}", "train.start_learning_steps=0", *overrides])
    spec, env = get_spec(task), make(task, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs, _ = env.reset(seed=0)
    agent = _ready(build_agent(cfg, obs_dim, act_dim, spec))
    rows = [_row(f"{name}: decision, safety mechanism off",
                 *median_ms(lambda: agent.act(obs, use_filter=False), repeats)),
            _row(f"{name}: decision", *median_ms(lambda: agent.act(obs), repeats))]
    if algo == "recovery-rl":  # eps_risk 0: every decision runs the recovery planner
        trig = _ready(build_agent(cfg.with_overrides(["recovery.eps_risk=0.0"]), obs_dim,
                                  act_dim, spec))
        rows.append(_row(f"{name}: decision, recovery triggered",
                         *median_ms(lambda: trig.act(obs), repeats)))
    decide = jax.jit(agent.decision(True))
    x = jnp.asarray(obs, jnp.float32)
    rows.append(_row(f"{name}: exported decision (jitted, deterministic)",
                     *median_ms(lambda: jax.block_until_ready(decide(x)), repeats)))
    # one episode's update phase on random transitions of the task's episode length
    n = spec.episode_steps
    rng = np.random.default_rng(0)
    ep = {"obs": rng.normal(size=(n, obs_dim)), "act": rng.uniform(-1, 1, (n, act_dim)),
          "reward": rng.normal(size=n), "cost": (rng.uniform(size=n) < 0.1) * 1.0,
          "obs_cost": np.zeros(n), "terminated": np.zeros(n),
          "next_obs": rng.normal(size=(n, obs_dim))}
    ep = {k: np.asarray(v, np.float32) for k, v in ep.items()}
    buf = ReplayBuffer(10 * n, obs_dim, act_dim, agent.buffer_members, rng)
    buf.add_episode(ep)
    agent.update(buf, fresh=ep)  # compile
    t0 = time.perf_counter()
    agent.update(buf, fresh=ep)
    upd = (time.perf_counter() - t0) * 1e3
    rows.append({"what": f"{name}: update after one {n}-step episode", "median_ms": upd,
                 "p90_ms": upd, "ratio_to_20ms": None})
    report = {"task": task, "algo": name, "repeats": repeats,
              "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
              "decisions": rows}
    if e2e_episodes > 0:
        from case_rl.training.trainer import Trainer

        with tempfile.TemporaryDirectory() as d:
            tr = Trainer(cfg.with_overrides([f"train.total_steps={e2e_episodes * n}"]), d,
                         show_progress=False, tensorboard=False)
            t0 = time.perf_counter()
            tr.train()
            report["end_to_end"] = {"env steps/s (incl. compile)":
                                    tr.env_steps / (time.perf_counter() - t0)}
    report["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return report
