"""Does CASE's actor follow its model's reward? (docs/notes/defaults-across-tasks.md, 39).

    python scripts/actor_model_probe.py RUN [--states 500] [--refit N --horizon K]

RUN is a CASE run directory with a checkpoint. From its replay buffer: each episode's mean
real reward and mean sum of squared actions (the control cost's argument on the MuJoCo
tasks), and a least-squares fit of the real reward on that sum. At buffer states, each
model member's predicted reward (mean over states) at the buffer's own actions, at zero
actions, at the saturated sign(a) and at the policy's deterministic action tanh(mu), and
how saturated that action is. An actor whose action earns less predicted reward than a
zero action, while its imagined return rises, is led by the critic's bootstrap or the
model's predicted states, not by the model's reward. Then eq. (3)'s objective (lambda 0:
the tail of the TD(lambda) returns), split into its two linear parts, the predicted rewards
(values set to 0) and the critic's bootstrap (rewards set to 0), for the policy with its
pre-tanh mean scaled by c = 1, 0.5, 0 (the same start states and noise): which part pays
for the policy's saturated actions. With ``--refit N`` the rollout part is repeated after
N more model steps on the buffer (a copy of the run; the NLL, plus a K-step open-loop loss
when ``--horizon`` K > 1, as ``model.rollout_horizon``): does a better fitted model still
drift?
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.actor import constrained_objective
from case_rl.agents.case.critics import ensemble_values, member_returns
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.core.policy import policy_mean_logstd
from case_rl.experiments.evaluate import load_agent
from case_rl.models.dynamics import predict_member
from case_rl.models.training import train_model_phase
from case_rl.training.checkpoint import find

sys.path.insert(0, str(Path(__file__).parent))
from quadruped_probe import copy_run  # noqa: E402  (a sibling script)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--states", type=int, default=500)
    ap.add_argument("--refit", type=int, default=0, help="more model steps, then again")
    ap.add_argument("--horizon", type=int, default=1, help="open-loop steps of the refit")
    args = ap.parse_args()
    agent, cfg = load_agent(args.run)
    ckpt = find(Path(args.run))
    if ckpt is None:
        raise SystemExit(f"{args.run}: no checkpoint (its buffer is read)")
    d = np.load(ckpt / "buffer.npz")
    n = int(d["size"])
    obs, act, rew, ep = d["obs"][:n], d["act"][:n], d["reward"][:n], d["episode"][:n]
    a2 = (act ** 2).sum(1)
    for e in np.unique(ep):
        m = ep == e
        print(f"episode {int(e) + 1}: mean real reward {rew[m].mean():.3f}, "
              f"mean sum a^2 {a2[m].mean():.3f}")
    c0, c1 = np.linalg.lstsq(np.stack([np.ones_like(a2), a2], 1), rew, rcond=None)[0]
    print(f"real reward ~ {c0:.3f} + {c1:.3f} * sum a^2 (least squares over the buffer)")

    p = agent.params
    idx = np.random.default_rng(0).choice(n, min(args.states, n), replace=False)
    s, a = jnp.asarray(obs[idx]), jnp.asarray(act[idx])

    def predicted(actions):  # [members]: each member's mean predicted reward
        r = eqx.filter_vmap(
            lambda net: predict_member(net, p.stats, s, actions, cfg.model).reward_mean)(p.model)
        return np.asarray(r.mean(1))

    mu, log_std = policy_mean_logstd(p.policy, s, cfg.actor, p.stats)
    pi = jnp.tanh(mu)
    print(f"policy tanh(mu): mean |a| {float(jnp.abs(pi).mean()):.3f}, share of components "
          f"beyond 0.9 {float((jnp.abs(pi) > 0.9).mean()):.3f}, mean std "
          f"{float(jnp.exp(log_std).mean()):.3f}")
    print(f"real reward at the buffer's actions: {rew[idx].mean():.3f}")
    for name, actions in (("buffer actions", a), ("zero actions", jnp.zeros_like(a)),
                          ("sign(a), saturated", jnp.sign(a)), ("policy tanh(mu)", pi)):
        r = predicted(actions)
        print(f"model reward at {name:20s}: members' mean {r.mean():7.3f} "
              f"(range {r.min():.3f} to {r.max():.3f})")

    drift(p, cfg, s, act.shape[1])
    if args.refit:
        tr = copy_run(Path(args.run))
        mcfg = dataclasses.replace(tr.agent.cfg.model, rollout_horizon=args.horizon,
                                   updates_per_step=None, updates_per_episode=50)
        model, opt = tr.agent.params.model, tr.agent.opt_states.model
        for _ in range(-(-args.refit // 50)):
            model, stats, opt, nll, _ = train_model_phase(model, opt, tr.buffer, mcfg, new=0)
        print(f"after {args.refit} more model steps at horizon {args.horizon} (NLL {nll:.1f}):")
        drift(eqx.tree_at(lambda q: (q.model, q.stats), p, (model, stats)), cfg, s,
              act.shape[1])


def drift(p, cfg, s, act_dim: int) -> None:
    """Eq. (3)'s objective, split, and the imagined reward by step, for the policy with
    its pre-tanh mean scaled by c."""
    key = jax.random.PRNGKey(0)
    for c in (1.0, 0.5, 0.0):
        last = p.policy.layers[-1]
        scale = jnp.concatenate([jnp.full(act_dim, c), jnp.ones(act_dim)])
        policy = eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), p.policy,
                             (last.weight * scale[:, None], last.bias * scale))
        traj = imagine_ensemble(policy, p.model, p.stats, s, key, cfg.critic.horizon,
                                cfg.actor, cfg.model)
        v = ensemble_values(p.value, traj.states, p.stats, cfg.critic)
        vs = ensemble_values(p.safety, traj.states, p.stats, cfg.critic)
        tail = cfg.actor.tail_start
        parts = {}
        for name, t, vv in (("rewards", traj, jnp.zeros_like(v)),
                            ("bootstrap", traj._replace(rewards=jnp.zeros_like(traj.rewards)),
                             v)):
            returns, costs = member_returns(t, vv, vs, cfg.critic)
            # eq. (3) at lambda = 0: the tail of the ensemble-mean reward returns
            parts[name] = float(constrained_objective(returns.mean(0), costs.mean(0), 0.0,
                                                      tail)[0])
        print(f"pre-tanh mean x {c}: eq. (3) objective {parts['rewards'] + parts['bootstrap']:8.3f}"
              f" = predicted rewards {parts['rewards']:8.3f} + critic bootstrap "
              f"{parts['bootstrap']:8.3f}; imagined reward per step "
              f"{float(traj.rewards.mean()):.3f}, "
              f"mean |a| {float(jnp.abs(traj.actions).mean()):.3f}")
        per_step = np.asarray(traj.rewards.mean(axis=(0, 2)))
        print("    imagined reward by step: " + " ".join(f"{r:.2f}" for r in per_step))
        # the members' spread: each member rolls its own trajectory from the same starts
        spread = np.asarray(traj.rewards.std(axis=0).mean(axis=1))
        print("    members' std of it:      " + " ".join(f"{r:.2f}" for r in spread))


if __name__ == "__main__":
    main()
