"""Which observation dimensions a run's dynamics model predicts badly.

    python scripts/model_error_by_dim.py RUN_DIR [--top 10] [--recent 1000]

Loads the run's newest parameters (final_params.eqx, else the checkpoint) and its
checkpointed replay buffer, and prints per observation dimension, on the buffer's newest
episode-length slice ("recent") and on the rest ("older"):

- the Gaussian NLL of the normalised delta under the ensemble's members (mean over members),
- the normalised squared error of the ensemble-mean delta,
- the excess kurtosis of the true delta (heavy tails: contact forces, impacts).

The model's held-out NLL in metrics.csv is the sum of the first column over dimensions (plus
the reward, cost and termination terms), so the rows at the top are what makes it large.
For dm_control tasks the dimension names follow the observation spec's order.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.experiments.evaluate import load_agent
from case_rl.models.dynamics import _raw, _reads_next_state, _split, gaussian_nll, normalise_obs
from case_rl.models.networks import apply_mlp


def dim_names(task: str, n: int) -> list[str]:
    """``key[i]`` names for a dm_control task (spec order), else ``obs[i]``."""
    if task.startswith("rwrl-"):
        from dm_control import suite

        from case_rl.envs.rwrl import RWRL_TASKS

        domain, name = RWRL_TASKS[task][:2]
        spec = suite.load(domain, name).observation_spec()
        names = [f"{k}[{i}]" for k, s in spec.items() for i in range(int(np.prod(s.shape)))]
        if len(names) == n:
            return names
    return [f"obs[{i}]" for i in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--top", type=int, default=10)
    ap.add_argument("--recent", type=int, default=1000, help="newest transitions to score "
                    "apart (one 1 000-step episode)")
    args = ap.parse_args()
    agent, cfg = load_agent(args.run_dir)
    p = agent.params
    buf = np.load(args.run_dir / "checkpoint" / "buffer.npz")
    n = int(buf["size"])
    obs, act, nxt = (np.asarray(buf[k][:n], np.float32) for k in ("obs", "act", "next_obs"))
    d = obs.shape[-1]

    @eqx.filter_jit
    def per_dim(o, a, nx):
        x = (jnp.concatenate([o, a], -1) - p.stats.in_mean) / p.stats.in_std
        target = (nx - o - p.stats.delta_mean) / p.stats.delta_std

        def member(m):
            nxt = normalise_obs(p.stats, nx) if _reads_next_state(m, cfg.model) else None
            mu, logvar, *_ = _split(_raw(m, x, apply_mlp, nxt), d, cfg.model)
            return gaussian_nll(target, mu, logvar), mu  # model_nll's term, per dimension

        nll, mu = eqx.filter_vmap(member)(p.model)
        return nll.mean((0, 1)), jnp.square(target - mu.mean(0)).mean(0), target

    split = max(n - args.recent, n // 2)
    names = dim_names(cfg.train.task, d)
    rows = {}
    for label, sl in (("recent", slice(split, n)), ("older", slice(0, split))):
        nll, se, target = (np.asarray(v) for v in per_dim(obs[sl], act[sl], nxt[sl]))
        z = target - target.mean(0)
        kurt = (z ** 4).mean(0) / np.maximum((z ** 2).mean(0) ** 2, 1e-12) - 3.0
        rows[label] = (nll, se, kurt)
    nll_r, se_r, kurt_r = rows["recent"]
    nll_o, se_o, _ = rows["older"]
    print(f"{args.run_dir}: {n} transitions, {d} observation dims; recent = the newest "
          f"{n - split}, older = the first {split}")
    print(f"summed delta NLL: recent {nll_r.sum():.1f}, older {nll_o.sum():.1f}")
    print(f"{'dim':<22} {'NLL recent':>10} {'NLL older':>10} {'SE recent':>10} "
          f"{'SE older':>9} {'kurtosis':>9}")
    for i in np.argsort(-nll_r)[:args.top]:
        print(f"{names[i]:<22} {nll_r[i]:10.2f} {nll_o[i]:10.2f} {se_r[i]:10.2f} "
              f"{se_o[i]:9.2f} {kurt_r[i]:9.1f}")
    groups = {}
    for i, nm in enumerate(names):
        groups.setdefault(nm.split("[")[0], []).append(i)
    if len(groups) > 1:
        print("by observation key (summed NLL recent / older):  " + "  ".join(
            f"{k} {nll_r[ix].sum():.0f}/{nll_o[ix].sum():.0f}" for k, ix in groups.items()))


if __name__ == "__main__":
    jax.config.update("jax_platforms", "cpu")
    main()
