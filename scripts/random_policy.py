"""A uniform random policy's return and violation rate on a task (the "random" column of
docs/results.md).

    python scripts/random_policy.py TASK [TASK ...] [--episodes 5] [--seed 100]
"""

from __future__ import annotations

import argparse

import numpy as np

from case_rl.envs import make


def random_policy(task: str, episodes: int, seed: int) -> tuple[float, float, float]:
    """(mean return, mean episode length, violation rate) over ``episodes`` episodes."""
    env, rng = make(task, seed=0), np.random.default_rng(seed)
    returns, lengths, costs = [], [], 0.0
    for k in range(episodes):
        env.reset(seed=seed + k)
        done, ret, n = False, 0.0, 0
        while not done:
            _, r, terminated, truncated, info = env.step(
                rng.uniform(-1, 1, env.action_space.shape))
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
    args = ap.parse_args()
    print(f"{'task':<32} {'return':>9} {'length':>7} {'violation %':>12}")
    for task in args.tasks:
        ret, length, rate = random_policy(task, args.episodes, args.seed)
        print(f"{task:<32} {ret:9.1f} {length:7.0f} {100 * rate:12.1f}")


if __name__ == "__main__":
    main()
