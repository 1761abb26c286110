"""Why does the model miss Ant's reward at the action extremes? (defaults-across-tasks.md, 41).

    python scripts/reward_fit_probe.py RUN [--steps 3000]

One plain softsign MLP (4 x 200, Adam 1e-3, batches of 256, seed 0) per variant, fitted
on RUN's replay buffer with inputs and targets standardised as the library does, scored
on the same rows: the reward alone by squared error; the normalised delta and the reward
together by squared error; the same together by the Gaussian NLL with learned log-
variances (the library's soft bounds -10 .. 0.5), plain (beta 0) and beta-NLL (beta 1).
Printed: the reward's absolute error binned by the action's sum of squares, and the
next state's error in delta stds. No ensemble, no bootstrap: the loss alone differs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from case_rl.models.dynamics import beta_gaussian_nll
from case_rl.training.checkpoint import find

BINS = ((0, 1), (1, 2), (2, 4), (4, 6), (6, 9))


def _bounded(raw, lo=-10.0, hi=0.5):
    # the library's soft log-variance bounds (dynamics._bounded_logvar) at their defaults
    return lo + jax.nn.softplus(hi - jax.nn.softplus(hi - raw) - lo)


def fit(x, y, n_out, loss_kind, steps, beta=0.0):
    net = eqx.nn.MLP(x.shape[1], n_out * (2 if loss_kind == "nll" else 1), 200, 4,
                     activation=jax.nn.soft_sign, key=jax.random.PRNGKey(0))
    opt = optax.adam(1e-3)
    state = opt.init(eqx.filter(net, eqx.is_array))

    def loss(m, xb, yb):
        out = jax.vmap(m)(xb)
        if loss_kind == "mse":
            return jnp.mean(jnp.square(out - yb))
        mu, logvar = out[:, :n_out], _bounded(out[:, n_out:])
        return jnp.mean(beta_gaussian_nll(yb, mu, logvar, beta).sum(-1))

    @eqx.filter_jit
    def step(m, s, xb, yb):
        g = eqx.filter_grad(loss)(m, xb, yb)
        u, s = opt.update(g, s, eqx.filter(m, eqx.is_array))
        return eqx.apply_updates(m, u), s

    rng = np.random.default_rng(0)
    for _ in range(steps):
        idx = rng.integers(0, len(x), 256)
        net, state = step(net, state, jnp.asarray(x[idx]), jnp.asarray(y[idx]))
    return np.asarray(jax.vmap(net)(jnp.asarray(x)))[:, :n_out]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()
    d = np.load(find(Path(args.run)) / "buffer.npz")
    n = int(d["size"])
    obs, act, nxt = (d[k][:n].astype(np.float32) for k in ("obs", "act", "next_obs"))
    rew = d["reward"][:n].astype(np.float32)
    x = np.concatenate([obs, act], 1)
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    delta = nxt - obs
    delta_n = (delta - delta.mean(0)) / (delta.std(0) + 1e-6)
    rew_n = (rew - rew.mean()) / (rew.std() + 1e-6)
    joint = np.concatenate([delta_n, rew_n[:, None]], 1)
    a2 = (act ** 2).sum(1)
    print(f"{n} rows of {args.run}, {args.steps} steps each")
    variants = (("reward alone, squared error", rew_n[:, None], "mse", 0.0),
                ("delta + reward, squared error", joint, "mse", 0.0),
                ("delta + reward, NLL (beta 0)", joint, "nll", 0.0),
                ("delta + reward, beta-NLL (beta 1)", joint, "nll", 1.0))
    for name, y, kind, beta in variants:
        pred = fit(x, y, y.shape[1], kind, args.steps, beta)
        err = np.abs(pred[:, -1] * (rew.std() + 1e-6) + rew.mean() - rew)
        bins = " ".join(f"[{lo}, {hi}) {err[(a2 >= lo) & (a2 < hi)].mean():.2f}"
                        for lo, hi in BINS if ((a2 >= lo) & (a2 < hi)).any())
        state = f"; next state {np.abs(pred[:, :-1] - delta_n).mean():.3f}" \
            if y.shape[1] > 1 else ""
        print(f"  {name:34s}: reward |error| {err.mean():.3f} by sum a^2: {bins}{state}")


if __name__ == "__main__":
    main()
