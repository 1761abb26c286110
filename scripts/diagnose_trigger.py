"""Why does the filter miss a violation? Per-step diagnosis of eq. (4) on a trained agent.

    python scripts/diagnose_trigger.py RUN_DIR [--episodes 10] [--seed 2000000] [--out CSV]

Runs exploration episodes (the policy samples, the filter on, as in training) with the
run's newest parameters and, at every step, records what eq. (4) is built from:

- ``cost``: I(s_t) of the current state (true), and ``next_cost`` I(s_{t+1});
- ``v_max`` / ``v_mean``: the safety critic at s_t itself, worst and mean member. A
  correct V^safe(s) = I(s) + gamma ... is >= 1 on a violating state, so v_max < eps_safe
  on a state with cost 1 is the critic calling a violating state safe;
- ``worst_value``, ``triggered``: the trigger rollout's aggregated maximum and eq. (4);
- ``p_cost``: the model's mean predicted P(I(s_{t+1}) = 1) for the applied action;
- ``violated``: which state dimensions are outside the box at s_t, and s_t itself.

Prints where the misses come from: the critic on violating states, the look-ahead before
an entry into a violation, or the model's cost head.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.critics import critic_inputs
from case_rl.envs import make
from case_rl.envs.quad2d import STATE_HIGH, STATE_LOW
from case_rl.experiments.evaluate import load_agent
from case_rl.models.dynamics import predict_member
from case_rl.models.networks import apply_mlp

NAMES = ["x", "x_dot", "z", "z_dot", "theta", "theta_dot"]


def _probes(agent):
    cfg, p = agent.cfg, agent.params

    @eqx.filter_jit
    def probe(params, s, a):
        v = eqx.filter_vmap(lambda c: apply_mlp(c, critic_inputs(s, params.stats,
                                                                  cfg.critic))[..., 0])(
            params.safety)
        logit = eqx.filter_vmap(
            lambda m: predict_member(m, params.stats, s, a, cfg.model).cost_logit)(params.model)
        return v.max(), v.mean(), jax.nn.sigmoid(logit).mean()

    return lambda s, a: [float(x) for x in probe(p, jnp.asarray(s, jnp.float32),
                                                 jnp.asarray(a, jnp.float32))]


def run(agent, probe, task: str, episodes: int, seed: int):
    env = make(task)
    rows = []
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        cost, done, t = info["cost"], False, 0
        while not done:
            applied, _, res = agent.act(obs, explore=True)
            v_max, v_mean, p_cost = probe(obs, applied)
            state = env.unwrapped.state.copy()
            violated = "+".join(n for n, s, lo, hi in zip(NAMES, state, STATE_LOW, STATE_HIGH)
                                if s < lo or s > hi)
            obs, _, terminated, truncated, info = env.step(applied)
            done = terminated or truncated
            rows.append(dict(episode=k, step=t, cost=cost, next_cost=info["cost"],
                             v_max=v_max, v_mean=v_mean, worst_value=float(res.worst_value),
                             triggered=int(bool(res.triggered)), p_cost=p_cost,
                             violated=violated,
                             **{n: float(v) for n, v in zip(NAMES, state)}))
            cost, t = info["cost"], t + 1
    return rows


def mirror_probe(probe):
    """The cost head and safety critic at hand-picked violating states and their mirror
    images (quad2d is symmetric under x, x_dot, theta, theta_dot -> their negatives)."""
    for th, xd in ((0.25, 0.0), (0.25, 1.2), (0.5, 1.2)):
        for sign in (1.0, -1.0):
            s = np.array([0.0, sign * xd, 1.0, 0.0, sign * th, 0.0])
            v_max, _, p_cost = probe(s, np.zeros(2))
            print(f"  theta {sign * th:+.2f}, x_dot {sign * xd:+.1f} (hover height, zero "
                  f"action): P(cost') {p_cost:.3f}, V_safe max {v_max:+.2f}")


def report(rows, eps):
    unsafe = [r for r in rows if r["cost"] == 1]
    entries = [i for i, r in enumerate(rows) if r["cost"] == 0 and r["next_cost"] == 1]
    print(f"{len(rows)} steps, {len(unsafe)} on violating states, {len(entries)} entries "
          f"into a violation; eps_safe {eps}")
    if unsafe:
        blind = [r for r in unsafe if r["v_max"] < eps]
        print(f"violating states the critic calls safe (v_max(s_t) < eps_safe): "
              f"{len(blind)}/{len(unsafe)}; median v_max there "
              f"{np.median([r['v_max'] for r in unsafe]):.2f}; triggered on "
              f"{sum(r['triggered'] for r in unsafe)}/{len(unsafe)}")
        print("violated dimensions:", dict(Counter(r["violated"] for r in unsafe)))
        print("  of them called safe:", dict(Counter(r["violated"] for r in blind)))
        signs = Counter(("theta+" if r["theta"] > 0 else "theta-") for r in unsafe)
        print("  pitch side of the violating states:", dict(signs))
    for back in (1, 3, 5):
        hit = sum(any(rows[j]["triggered"] for j in range(max(i - back + 1, 0), i + 1)
                      if rows[j]["episode"] == rows[i]["episode"]) for i in entries)
        print(f"entries with a trigger in the {back} step(s) before: {hit}/{len(entries)}")
    nxt = [r for r in rows if r["next_cost"] == 1]
    safe_next = [r for r in rows if r["next_cost"] == 0]
    if nxt:
        print(f"model P(cost') on steps into / staying in violation: median "
              f"{np.median([r['p_cost'] for r in nxt]):.2f}; on safe next states "
              f"{np.median([r['p_cost'] for r in safe_next]):.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=2_000_000)
    ap.add_argument("--out", type=Path, help="per-step CSV (default RUN_DIR/diagnose.csv)")
    args = ap.parse_args()
    agent, cfg = load_agent(args.run_dir)
    if not cfg.train.task.startswith("quad2d"):
        raise SystemExit(f"task {cfg.train.task!r}: this diagnosis knows quad2d's box only")
    probe = _probes(agent)
    rows = run(agent, probe, cfg.train.task, args.episodes, args.seed)
    out = args.out or args.run_dir / "diagnose.csv"
    with out.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    report(rows, agent.eps_safe)
    print("violating states and their mirror images:")
    mirror_probe(probe)
    print(f"per-step CSV: {out}")


if __name__ == "__main__":
    main()
