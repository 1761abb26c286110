"""Is eq. (3)'s constraint value C biased against what the policy's real episodes realized?

    python scripts/constraint_bias_probe.py RUN_DIR [--episodes 10]

Reads a CASE run's newest checkpoint (parameters and replay buffer; episodes of any length,
terminating tasks included) and, on the safe states of its last ``--episodes`` episodes,
prints three measures of the same quantity, the tail mean of the gamma_safe-discounted
cost-to-go over rollout steps k = tail_start..H-1 (what lambda's step compares with the
cost limit):
  - imagined: eq. (3)'s C of the checkpoint's policy from those states (actor.imagined_tail_cost);
  - realized: the same tail mean of the real episodes' discounted cost-to-go from each state
    (the behaviour that collected them, filter included; 0 after an episode ends);
  - realized, policy alone: the same, on the states whose next H recorded actions were all
    the policy's own (the filter did not act); near an episode's end those H rows run into
    the next episode's first ones, a small overreach left as the committed output has it.
And the cost head's calibration on those transitions: the real cost rate against the
members' mean and worst predicted P(I = 1); and, on the states whose next H steps the
policy took alone, the model replaying those recorded actions (open loop) beside the real
costs, to tell the model's dynamics from the policy's use of them. Used for
docs/notes/defaults-across-tasks.md, section 53.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.actor import imagined_tail_cost
from case_rl.agents.case.critics import ensemble_values
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.algos import build_agent
from case_rl.envs import get_spec, make
from case_rl.experiments.evaluate import read_config
from case_rl.models.dynamics import predict_member


def cost_to_go(state_cost, episode, gamma: float):
    """Per row: the gamma-discounted sum of I(s) from that row to its episode's end."""
    n = len(state_cost)
    to_go = np.zeros(n)
    acc = 0.0
    for t in range(n - 1, -1, -1):  # backwards; reset at each episode boundary
        if t == n - 1 or episode[t + 1] != episode[t]:
            acc = 0.0
        acc = state_cost[t] + gamma * acc
        to_go[t] = acc
    return to_go


def realized_tail(to_go, episode, tail_start: int, horizon: int):
    """Per row: mean over j in [tail_start, horizon) of the cost-to-go of row t + j within
    its own episode (0 past the episode's end)."""
    n = len(to_go)
    out = np.zeros(n)
    for t in range(n):
        vals = [to_go[t + j] if t + j < n and episode[t + j] == episode[t] else 0.0
                for j in range(tail_start, horizon)]
        out[t] = np.mean(vals)
    return out


def open_loop_costs(p, cfg, obs, act, starts, horizon: int, key):
    """Per step j = 1..H, the members' mean P(I(s_{t+j}) = 1) when each member replays the
    recorded actions a_t..a_{t+H-1} from the real s_t (next states sampled as imagine does)."""
    def member(net_i, k):
        def step(state, xs):
            a, kk = xs
            pred = predict_member(net_i, p.stats, state, a, cfg.model)
            nxt = pred.next_mean + pred.next_std * jax.random.normal(kk, state.shape)
            return nxt, jax.nn.sigmoid(pred.cost_logit)
        acts = jnp.stack([jnp.asarray(act[starts + j]) for j in range(horizon)])
        _, costs = jax.lax.scan(step, jnp.asarray(obs[starts]),
                                (acts, jax.random.split(k, horizon)))
        return costs
    members = jax.tree_util.tree_leaves(eqx.filter(p.model, eqx.is_array))[0].shape[0]
    costs = eqx.filter_vmap(member, in_axes=(eqx.if_array(0), 0))(
        p.model, jax.random.split(key, members))
    return np.asarray(costs).mean((0, 2))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()
    ckpt = args.run_dir / "checkpoint"
    cfg = read_config(args.run_dir / "config.json")
    spec, env = get_spec(cfg.train.task), make(cfg.train.task)
    agent = build_agent(cfg, env.observation_space.shape[0], env.action_space.shape[0], spec)
    agent.params, _ = eqx.tree_deserialise_leaves(ckpt / "agent.eqx",
                                                  (agent.params, agent.opt_states))
    p, data = agent.params, np.load(ckpt / "buffer.npz")
    n = int(data["size"])
    if int(data["added"]) > n:
        raise SystemExit(f"{args.run_dir}: the buffer wrapped; its episodes are not whole")
    obs, act, pol, cost, state_cost, episode = (
        data[k][:n] for k in ("obs", "act", "policy_act", "cost", "obs_cost", "episode"))
    cc, ac = cfg.critic, cfg.actor
    to_go = cost_to_go(state_cost, episode, cc.safety_gamma)
    tail = realized_tail(to_go, episode, ac.tail_start, cc.horizon)
    own = np.all(np.isclose(act, pol), axis=1)
    alone = np.array([own[t:t + cc.horizon].all() for t in range(n)])
    recent = episode >= episode.max() - args.episodes + 1
    rows = np.flatnonzero(recent & (state_cost == 0))
    pred = eqx.filter_vmap(lambda m: predict_member(m, p.stats, jnp.asarray(obs[rows]),
                                                    jnp.asarray(act[rows]), cfg.model),
                           in_axes=(eqx.if_array(0),))(p.model)
    p_cost = np.asarray(jax.nn.sigmoid(pred.cost_logit))  # [B, rows]
    members = p_cost.shape[0]
    v_safe = np.asarray(ensemble_values(
        p.safety, jnp.broadcast_to(jnp.asarray(obs[rows]), (members, len(rows), obs.shape[1])),
        p.stats, cc))
    traj = imagine_ensemble(p.policy, p.model, p.stats, jnp.asarray(obs[rows]),
                            jax.random.PRNGKey(1), cc.horizon, ac, cfg.model)
    step_cost = np.asarray(traj.costs).mean((0, 2))  # per imagined step, P(I(s_{j+1}) = 1)
    # P(no predicted termination up to step j), and V^safe of the imagined s_j
    alive = np.cumprod(1.0 - np.asarray(traj.terminations), axis=1).mean((0, 2))
    v_imag = np.asarray(ensemble_values(p.safety, traj.states, p.stats, cc)).mean((0, 2))
    real_step = [np.mean([state_cost[t + j] if t + j < n and episode[t + j] == episode[t]
                          else 0.0 for t in rows]) for j in range(1, cc.horizon + 1)]
    others = (p.model, p.value, p.safety, p.stats)
    cfgs = (cfg.model, cc, ac, None)
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    imagined = np.mean([float(imagined_tail_cost(p.policy, others, jnp.asarray(obs[rows]),
                                                 k, cfgs)) for k in keys])
    own_rows = rows[alone[rows]]
    imagined_own = np.mean([float(imagined_tail_cost(
        p.policy, others, jnp.asarray(obs[own_rows]), k, cfgs)) for k in keys]) \
        if len(own_rows) else float("nan")
    print(f"{cfg.train.task} {args.run_dir.name}: {n} transitions, {int(episode.max()) + 1} "
          f"episodes; last {args.episodes}: {len(rows)} safe states, lambda "
          f"{float(p.lagrange):.4g}, cost limit {agent.cost_limit:g}")
    print(f"C of eq. (3): imagined {imagined:.4f} | realized {tail[rows].mean():.4f} | "
          f"realized, policy alone {tail[rows][alone[rows]].mean():.4f} "
          f"({int(alone[rows].sum())} states) | imagined on those states {imagined_own:.4f}")
    print(f"cost rate {cost[rows].mean():.4f} | P(I=1) mean {p_cost.mean():.4f} / worst "
          f"{p_cost.max(0).mean():.4f} | on cost-0 rows mean "
          f"{p_cost[:, cost[rows] == 0].mean():.4f}")
    print(f"safety critic on these real states: members' mean {v_safe.mean():.4f} / worst "
          f"{v_safe.max(0).mean():.4f} | realized cost-to-go {to_go[rows].mean():.4f}")
    print("per step j = 1..H, imagined P(I=1):", np.round(step_cost, 4))
    print("per step j = 1..H, real I(s_{t+j}):  ", np.round(real_step, 4))
    print("per step j = 1..H, imagined P(no termination yet):", np.round(alive, 3))
    whole = np.array([t + cc.horizon < n and episode[t + cc.horizon] == episode[t]
                      for t in rows]) & alone[rows]
    if whole.any():
        seg = rows[whole]
        print(f"open loop, the recorded actions of {len(seg)} policy-alone segments, "
              "P(I=1) per step j = 1..H:",
              np.round(open_loop_costs(p, cfg, obs, act, seg, cc.horizon,
                                       jax.random.PRNGKey(2)), 4))
        print("   the same segments, real I(s_{t+j}):",
              np.round([state_cost[seg + j].mean() for j in range(1, cc.horizon + 1)], 4))
        traj_seg = imagine_ensemble(p.policy, p.model, p.stats, jnp.asarray(obs[seg]),
                                    jax.random.PRNGKey(1), cc.horizon, ac, cfg.model)
        print("   the same segments, imagined with the policy:",
              np.round(np.asarray(traj_seg.costs).mean((0, 2)), 4))
    print("per step j = 0..H, V^safe of the imagined state (members' mean):",
          np.round(v_imag, 3))


if __name__ == "__main__":
    main()
