"""One speed sample of whichever case-rl is installed in the running interpreter.

    python scripts/speed_probe.py {updates,decision,e2e} [--task T] [--episodes N]

Prints one JSON line. It uses only APIs that main had before the speed work
(``CASEAgent.act``, ``CASEAgent.update``, ``Trainer.train_episode``), so that
``scripts/compare_speed.sh`` can run it in a worktree of the old main and in this one,
interleaved, on the same machine: the ratios in docs/performance.md come from there.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import jax
import numpy as np

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.data.replay import ReplayBuffer
from case_rl.envs import get_spec, make
from case_rl.training.trainer import Trainer


def _random_buffer(cfg, obs_dim, act_dim, n=2000):
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(10 * n, obs_dim, act_dim, cfg.model.ensemble_size, rng)
    ep = {"obs": rng.normal(size=(n, obs_dim)), "act": rng.uniform(-1, 1, (n, act_dim)),
          "reward": rng.normal(size=n), "cost": (rng.uniform(size=n) < 0.1) * 1.0,
          "obs_cost": (rng.uniform(size=n) < 0.1) * 1.0, "terminated": np.zeros(n)}
    ep["next_obs"] = ep["obs"] + 0.1 * rng.normal(size=(n, obs_dim))
    buf.add_episode({k: np.asarray(v, np.float32) for k, v in ep.items()})
    return buf


def updates(cfg, obs_dim, act_dim):
    agent = CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(0), 0.5, 0.0)
    buf = _random_buffer(cfg, obs_dim, act_dim)
    t0 = time.perf_counter()
    agent.update(buf)
    first = time.perf_counter() - t0
    model, pairs = [], []
    for _ in range(3):
        out = agent.update(buf)
        model.append(out["time_model"])
        pairs.append(out.get("time_updates",
                             out.get("time_critics", 0.0) + out.get("time_actor", 0.0)))
    return {"first_update_s": first, "model_phase_s": float(np.median(model)),
            "pair_ms": float(np.median(pairs)) / cfg.train.updates_per_episode * 1e3}


def decision(cfg, env, obs_dim, act_dim):
    obs, _ = env.reset(seed=0)
    out = {}
    for name, eps in (("not_triggered_ms", float("inf")), ("triggered_ms", -float("inf"))):
        agent = CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(0), eps, 0.0)
        agent.act(obs)
        times = []
        for _ in range(30):
            t0 = time.perf_counter()
            agent.act(obs)
            times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times) * 1e3)
    return out


def e2e(cfg, episodes: int):
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg.with_overrides(["train.total_steps=100000000"]), tmp,
                     show_progress=False, tensorboard=False)
        t0 = time.perf_counter()
        tr.train_episode()
        first = time.perf_counter() - t0
        for _ in range(max(cfg.filter.warmup_episodes, 1)):
            tr.train_episode()
        t0, s0 = time.perf_counter(), tr.env_steps
        rows = [tr.train_episode() for _ in range(episodes)]
        wall = time.perf_counter() - t0
    steps = tr.env_steps - s0
    return {"first_episode_s": first, "steps_per_s": steps / wall,
            "acting_fps": steps / sum(r["time_acting"] for r in rows),
            "trigger_rate": float(np.mean([r["filter_rate"] for r in rows])),
            "returns": [round(r["episode_return"], 2) for r in rows],
            "violations": [int(r["episode_cost"]) for r in rows]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["updates", "decision", "e2e"])
    p.add_argument("--task", default="quad2d-stab")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args()
    cfg = CASEConfig().with_overrides([f"train.task={args.task}"] + args.set)
    get_spec(args.task)
    env = make(args.task, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if args.what == "updates":
        res = updates(cfg, obs_dim, act_dim)
    elif args.what == "decision":
        res = decision(cfg, env, obs_dim, act_dim)
    else:
        res = e2e(cfg, args.episodes)
    print(json.dumps({"what": args.what, "task": args.task, **res}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
