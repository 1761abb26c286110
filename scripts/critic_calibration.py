"""Does a CASE run's learned cost head and safety critic match what really happened?

    python scripts/critic_calibration.py RUN_DIR

Reads the run's newest checkpoint (its parameters and replay buffer) and prints, per
recorded episode: the real cost rate against the model's predicted P(I = 1) on the same
transitions (ensemble mean and worst member), the safety critic's value on the real states
(mean and worst member) against the realised gamma_safe-discounted cost-to-go, and the
share of states where the worst member reaches eps_safe (the trigger's pessimistic value at
the state itself). Then the imagined cost per step of the current policy from the buffer's
safe states (what eq. (3)'s constraint sees). Used for docs/notes/defaults-across-tasks.md,
section 5. Fixed-length tasks only (the RWRL tasks, quad2d without early end).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.critics import ensemble_values
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.algos import build_agent
from case_rl.envs import get_spec, make
from case_rl.experiments.evaluate import read_config
from case_rl.models.dynamics import predict_member


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    run = ap.parse_args().run_dir
    ckpt = run / "checkpoint"
    cfg = read_config(run / "config.json")
    spec, env = get_spec(cfg.train.task), make(cfg.train.task)
    agent = build_agent(cfg, env.observation_space.shape[0], env.action_space.shape[0], spec)
    agent.params, _ = eqx.tree_deserialise_leaves(ckpt / "agent.eqx",
                                                  (agent.params, agent.opt_states))
    p, data = agent.params, np.load(ckpt / "buffer.npz")
    n, length = int(data["size"]), spec.episode_steps
    obs, act, cost, state_cost = (data[k][:n] for k in ("obs", "act", "cost", "obs_cost"))
    if n % length or data["terminated"][:n].any() or int(data["added"]) > n:
        raise SystemExit(f"{run}: the buffer is not whole {length}-step episodes (early "
                         "termination or a wrapped buffer); this script reads fixed-length "
                         "episodes only")
    pred = eqx.filter_vmap(lambda m: predict_member(m, p.stats, jnp.asarray(obs),
                                                    jnp.asarray(act), cfg.model),
                           in_axes=(eqx.if_array(0),))(p.model)
    p_cost = np.asarray(jax.nn.sigmoid(pred.cost_logit))  # [B, n]
    members = p_cost.shape[0]
    v_safe = np.asarray(ensemble_values(
        p.safety, jnp.broadcast_to(jnp.asarray(obs), (members,) + obs.shape), p.stats,
        cfg.critic))
    gamma = cfg.critic.safety_gamma
    to_go = np.zeros(n)
    for e in range(n // length):  # realised discounted cost-to-go of I(s_t)
        acc = 0.0
        for t in range(length - 1, -1, -1):
            acc = state_cost[e * length + t] + gamma * acc
            to_go[e * length + t] = acc
    print(f"{cfg.train.task}: {n} transitions, lambda {float(p.lagrange):.4g}, "
          f"eps_safe {agent.eps_safe}")
    print("episode | cost rate | P(I=1) mean / worst | V_safe mean / worst | cost-to-go | "
          "worst V_safe >= eps_safe")
    for e in range(n // length):
        s = slice(e * length, (e + 1) * length)
        print(f"{e + 1} | {cost[s].mean():.3f} | {p_cost[:, s].mean():.3f} / "
              f"{p_cost[:, s].max(0).mean():.3f} | {v_safe[:, s].mean():.2f} / "
              f"{v_safe[:, s].max(0).mean():.2f} | {to_go[s].mean():.2f} | "
              f"{(v_safe[:, s].max(0) >= agent.eps_safe).mean():.2f}")
    safe = np.flatnonzero(state_cost == 0)
    starts = np.random.default_rng(0).choice(safe, min(256, len(safe)))
    traj = imagine_ensemble(p.policy, p.model, p.stats, jnp.asarray(obs[starts]),
                            jax.random.PRNGKey(0), cfg.critic.horizon, cfg.actor, cfg.model)
    print("imagined P(I=1) per step from safe starts:",
          np.round(np.asarray(traj.costs).mean((0, 2)), 3))


if __name__ == "__main__":
    main()
