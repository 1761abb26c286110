"""Does eq. (3)'s constraint read the current policy's states? (defaults-across-tasks.md, 51).

    python scripts/constraint_starts_probe.py RUN [--recent 2000] [--batches 4]

With RUN's newest parameters and replay buffer: the imagined tail cost return C that
lambda's step reads (``actor_loss``'s ``cost_return``), from 512 safe start states drawn
from the whole buffer (the paper's S_safe) and from the safe states among the last
``--recent`` transitions, each the mean over ``--batches`` draws and rollout keys; beside
it the cost limit and lambda. A C above the limit from the whole buffer and below it from
the recent states is a multiplier priced on states the policy no longer visits.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.actor import actor_loss
from case_rl.experiments.evaluate import load_agent
from case_rl.training.checkpoint import find


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--recent", type=int, default=2000)
    ap.add_argument("--batches", type=int, default=4)
    args = ap.parse_args()
    agent, cfg = load_agent(args.run)
    ckpt = find(Path(args.run))
    if ckpt is None:
        raise SystemExit(f"{args.run}: no checkpoint (the replay buffer is read from it)")
    data = np.load(ckpt / "buffer.npz")
    n = int(data["size"])
    if n != int(data["added"]):
        raise SystemExit("the buffer has wrapped; this probe reads rows in insertion order")
    obs, safe = data["obs"][:n], data["obs_cost"][:n] == 0
    p = agent.params
    others = (p.model, p.value, p.safety, p.stats)
    cfgs = (cfg.model, cfg.critic, cfg.actor, agent.cost_fn)
    rng = np.random.default_rng(0)
    pool = np.flatnonzero(safe)
    print(f"{args.run}: {n} transitions, lambda {float(p.lagrange):.2f}, "
          f"cost limit {agent.cost_limit}")
    for name, idx in (("all safe states", pool),
                      (f"safe among the last {args.recent}", pool[pool >= n - args.recent])):
        c = [float(actor_loss(p.policy, others, jnp.asarray(obs[rng.choice(idx, 512)]),
                              jax.random.PRNGKey(k), p.lagrange, cfgs)[1]["cost_return"])
             for k in range(args.batches)]
        print(f"  {name:32s} ({idx.size:6d} states): C = {np.mean(c):.3f}")


if __name__ == "__main__":
    main()
