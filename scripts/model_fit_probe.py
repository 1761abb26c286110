"""How well does a model of RUN's config fit RUN's data? (docs/notes/defaults-across-tasks.md, 40).

    python scripts/model_fit_probe.py RUN [--steps 3000] [--test RUN2] [--set model.KEY=VALUE ...]

A fresh model (RUN's model config with the overrides, seed 0) is trained ``--steps`` NLL
steps on RUN's replay buffer by the library's own model phase; then, on the rows of
``--test`` (another run of the same task: rows the model never saw; default RUN itself),
the ensemble-mean reward's absolute error binned by the action's sum of squares (the
control cost is 0.5 times it on Ant, 0.1 on HalfCheetah, 0.001 on Hopper and Walker2d),
and the next state's error in units of the delta's std. Beside it the least-squares fit
of the reward on [1, s, a, a^2] over the same rows: what a model that fits the control
cost reaches.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.models.dynamics import init_model, make_model_optimizer, predict_member
from case_rl.models.training import train_model_phase
from case_rl.training.checkpoint import find

sys.path.insert(0, str(Path(__file__).parent))
from quadruped_probe import copy_run  # noqa: E402  (a sibling script)

BINS = ((0, 1), (1, 2), (2, 4), (4, 6), (6, 8.1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--test", help="another run of the task whose rows are scored")
    ap.add_argument("--set", action="append", default=[], metavar="model.KEY=VALUE")
    args = ap.parse_args()
    tr = copy_run(Path(args.run))
    # the run's own config with the overrides, parsed and validated as by `--set`
    model_cfg = tr.cfg.with_overrides(args.set).model
    # one phase = 50 steps on the whole buffer, as a run's phase after an episode
    cfg = dataclasses.replace(model_cfg, updates_per_step=None, updates_per_episode=50)
    b = tr.buffer
    model = init_model(jax.random.PRNGKey(0), b.view("obs").shape[1], b.view("act").shape[1],
                       cfg)
    opt = make_model_optimizer(cfg).init(eqx.filter(model, eqx.is_array))
    t0 = time.time()
    for _ in range(args.steps // 50):
        model, stats, opt, nll, _ = train_model_phase(model, opt, b, cfg, new=0)
    d = np.load(find(Path(args.test or args.run)) / "buffer.npz")
    n = int(d["size"])
    obs, act, rew, nxt = d["obs"][:n], d["act"][:n], d["reward"][:n], d["next_obs"][:n]
    pred = eqx.filter_vmap(
        lambda m: predict_member(m, stats, jnp.asarray(obs), jnp.asarray(act), cfg),
        in_axes=(eqx.if_array(0),))(model)
    r_model = np.asarray(pred.reward_mean).mean(0)
    x = np.concatenate([np.ones((n, 1)), obs, act, act ** 2], 1)
    r_lin = x @ np.linalg.lstsq(x, rew, rcond=None)[0]
    state_err = np.abs(np.asarray(pred.next_mean).mean(0) - nxt) / np.asarray(stats.delta_std)
    a2 = (act ** 2).sum(1)
    print(f"{' '.join(args.set) or 'the run config'}: {args.steps} steps "
          f"({time.time() - t0:.0f} s), "
          f"last NLL {nll:.1f}; scored on {n} rows of {args.test or args.run}")
    for lo, hi in BINS:
        m = (a2 >= lo) & (a2 < hi)
        if m.sum():
            print(f"  sum a^2 in [{lo}, {hi}): {m.sum():5d} rows, real reward "
                  f"{rew[m].mean():6.2f}, |model error| {np.abs(r_model[m] - rew[m]).mean():.2f}"
                  f", |least squares on [1, s, a, a^2]| {np.abs(r_lin[m] - rew[m]).mean():.2f}")
    print(f"  all rows: reward |error| {np.abs(r_model - rew).mean():.3f}; next state |error| "
          f"/ delta std {state_err.mean():.3f}")


if __name__ == "__main__":
    main()
