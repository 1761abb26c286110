"""A uniform random policy's return and violation rate on a task (the "random" column of
docs/results.md), or, with ``--constant A``, those of holding every action component at
+A and at -A (where the actions are joint targets, as on rwrl-quadruped, this shows which
actions the constraint allows).

    python scripts/random_policy.py TASK [TASK ...] [--episodes 5] [--seed 100]
    python scripts/random_policy.py rwrl-quadruped --constant 0 0.3 0.45 0.55 1 --episodes 2
"""

from __future__ import annotations

import argparse

import numpy as np

from case_rl.envs import make


def random_policy(task: str, episodes: int, seed: int,
                  constant: float | None = None) -> tuple[float, float, float]:
    """(mean return, mean episode length, violation rate) over ``episodes`` episodes; with
    ``constant``, even episodes hold every component at +constant, odd ones at -constant."""
    env, rng = make(task, seed=0), np.random.default_rng(seed)
    shape = env.action_space.shape
    returns, lengths, costs = [], [], 0.0
    for k in range(episodes):
        env.reset(seed=seed + k)
        done, ret, n = False, 0.0, 0
        while not done:
            action = (rng.uniform(-1, 1, shape) if constant is None
                      else np.full(shape, constant if k % 2 == 0 else -constant))
            _, r, terminated, truncated, info = env.step(action)
            ret, n, costs = ret + r, n + 1, costs + info["cost"]
            done = terminated or truncated
        returns.append(ret)
        lengths.append(n)
    return float(np.mean(returns)), float(np.mean(lengths)), costs / sum(lengths)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tasks", nargs="+")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--constant", type=float, nargs="+", metavar="A",
                    help="hold every action component at +A / -A instead (in [0, 1])")
    args = ap.parse_args()
    print(f"{'task':<32} {'action':>9} {'return':>9} {'length':>7} {'violation %':>12}")
    for task in args.tasks:
        for constant in args.constant or [None]:
            ret, length, rate = random_policy(task, args.episodes, args.seed, constant)
            what = "uniform" if constant is None else f"+/-{constant:g}"
            print(f"{task:<32} {what:>9} {ret:9.1f} {length:7.0f} {100 * rate:12.1f}")


if __name__ == "__main__":
    main()
