"""What the learned parts of a CASE run on rwrl-cartpole say about the slider constraint.

    python scripts/probe_cartpole.py RUN_DIR

Prints, for the run's newest parameters (final_params.eqx, else the checkpoint):

- the cost head's P(I(s') = 1) against |x'| on the run's own replay buffer (binned);
- the safety critic (worst / mean member) and the policy's mean action on a grid of cart
  positions x and velocities x_dot with the pole hanging down, and what the filter applies
  there (eq. 4 trigger, eq. 5 plan);
- the share of buffer states where the policy's mean action is saturated (|a| > 0.99).

The observation is [x, cos(theta), sin(theta), x_dot, theta_dot]; |x| >= 0.6 violates.
"""

from __future__ import annotations

import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.critics import critic_inputs
from case_rl.core.policy import policy_mean_action
from case_rl.experiments.evaluate import load_agent
from case_rl.models.dynamics import predict_member
from case_rl.models.networks import apply_mlp


def main(run_dir: Path) -> None:
    agent, cfg = load_agent(run_dir)
    p = agent.params
    buf = np.load(run_dir / "checkpoint" / "buffer.npz")
    n = int(buf["size"])
    obs, act, nxt = (jnp.asarray(buf[k][:n]) for k in ("obs", "act", "next_obs"))
    cost = buf["cost"][:n]

    p_cost = eqx.filter_jit(lambda s, a: eqx.filter_vmap(
        lambda m: jax.nn.sigmoid(predict_member(m, p.stats, s, a, cfg.model).cost_logit))(
            p.model).mean(0))
    safety = eqx.filter_jit(lambda s: eqx.filter_vmap(
        lambda c: apply_mlp(c, critic_inputs(s, p.stats, cfg.critic))[..., 0])(p.safety))
    mean_action = eqx.filter_jit(lambda s: policy_mean_action(p.policy, s, cfg.actor, p.stats))

    pc, x = np.asarray(p_cost(obs, act)), np.abs(np.asarray(nxt[:, 0]))
    print(f"{run_dir}: {n} transitions, {cost.mean():.1%} of them violating")
    print("cost head P(I(s')=1) by |x'|:  " + "  ".join(
        f"[{lo},{hi}) {pc[(x >= lo) & (x < hi)].mean():.3f}"
        for lo, hi in ((0, .4), (.4, .55), (.55, .6), (.6, .65), (.65, .8), (.8, 9))
        if ((x >= lo) & (x < hi)).any()))
    a = np.asarray(mean_action(obs))
    print(f"policy mean action saturated (|a| > 0.99) on {np.mean(np.abs(a) > 0.99):.1%} of "
          f"buffer states; mean action {a.mean():+.2f}")
    print(f"{'x':>5} {'x_dot':>6} {'V max':>7} {'V mean':>7} {'trig':>5} {'pi(s)':>6} "
          f"{'applied':>8}")
    for xv in (0.0, 0.3, 0.5, 0.7, 1.0):
        for xd in (-1.0, 0.0, 1.0):
            s = np.array([xv, -1.0, 0.0, xd, 0.0], np.float32)
            v = np.asarray(safety(jnp.asarray(s)))
            applied, proposed, info = agent.act(s, explore=False)
            print(f"{xv:5.1f} {xd:6.1f} {v.max():7.2f} {v.mean():7.2f} "
                  f"{str(bool(info.triggered)):>5} {float(proposed[0]):+6.2f} "
                  f"{float(applied[0]):+8.2f}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
