"""Does the safety filter lower violations at the real states where it acts?

    python scripts/filter_counterfactual.py RUN_DIR [--episodes 30] [--steps 60] [--repeats 3]
        [--set KEY=VALUE ...]

Reads a CASE run's newest checkpoint (parameters and replay buffer) of a MuJoCo task whose
observation is the simulator's state without the root's x position (Hopper, Walker2d and
HalfCheetah velocity: obs = qpos[1:], qvel; checked state by state, a state whose velocity
the env clipped is skipped). It prints:
  - where the run's violations fell: on steps where the filter's action was applied or
    the policy's own, and in the last 40 steps of an episode that terminated (a fall);
  - from each state where the filter began to act (an onset: the policy's action was
    applied on the step before) in the last ``--episodes`` episodes: what the recorded
    episode did over the next ``--steps`` steps, and what the checkpoint's agent does from
    the same simulator state in the real env, ``--repeats`` times with its filter and as
    many without it (sampled actions, as in exploration).
``--set`` overrides the checkpoint's config for the agent's rollouts (e.g. a longer
``filter.horizon``: the same parameters with another filter). So it tells a filter whose
plans fail (the agent with the filter violates as often as without it) from a policy that
leans on its filter (the agent alone violates far more).
Used for docs/notes/defaults-across-tasks.md, section 54.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import numpy as np

from case_rl.algos import build_agent
from case_rl.envs import get_spec, make
from case_rl.experiments.evaluate import read_config


def onsets(acted, episode):
    """Rows where the filter acted and the row before (same episode) it did not."""
    first = np.r_[True, episode[1:] != episode[:-1]]
    return np.flatnonzero(acted & (first | ~np.r_[False, acted[:-1]]))


def steps_to_end(episode):
    """Per row: rows left in its episode after it."""
    last = np.r_[episode[1:] != episode[:-1], True]
    out, c = np.zeros(len(episode), int), 0
    for t in range(len(episode) - 1, -1, -1):
        c = 0 if last[t] else c + 1
        out[t] = c
    return out


def rollout(agent, env, state_obs, nq, steps: int, use_filter: bool, seed: int):
    """(violations, fell, filter steps) of the agent from the simulator state of
    ``state_obs`` (root x set to 0: none of these tasks' dynamics depends on it)."""
    env.reset(seed=seed)
    sim = env.unwrapped
    sim.set_state(np.r_[0.0, state_obs[:nq - 1]], state_obs[nq - 1:])
    obs = sim._get_obs()
    if not np.allclose(obs, state_obs, atol=1e-5):
        raise SystemExit("the observation is not the simulator's state: this task is not "
                         "supported by the counterfactual")
    viol = acted = 0
    for _ in range(steps):
        a, a_pi, _ = agent.act(obs, explore=True, use_filter=use_filter)
        acted += int(np.any(a != a_pi))
        obs, _, terminated, _, info = env.step(a)
        viol += int(info["cost"] > 0)
        if terminated:
            return viol, 1, acted
    return viol, 0, acted


def summary(name, rows):
    a = np.asarray(rows, float)
    print(f"{name}: violations per onset {a[:, 0].mean():.3f}, share with a violation "
          f"{np.mean(a[:, 0] > 0):.2f}, share fallen {a[:, 1].mean():.2f}, filter steps "
          f"{a[:, 2].mean():.1f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    cfg = read_config(args.run_dir / "config.json").with_overrides(args.set)
    spec, env = get_spec(cfg.train.task), make(cfg.train.task, seed=0)
    agent = build_agent(cfg, env.observation_space.shape[0], env.action_space.shape[0], spec)
    agent.params, _ = eqx.tree_deserialise_leaves(args.run_dir / "checkpoint" / "agent.eqx",
                                                  (agent.params, agent.opt_states))
    data = np.load(args.run_dir / "checkpoint" / "buffer.npz")
    n = int(data["size"])
    obs, act, pol, cost, term, episode = (
        data[k][:n] for k in ("obs", "act", "policy_act", "cost", "terminated", "episode"))
    acted = ~np.all(np.isclose(act, pol), axis=1)
    falling = np.isin(episode, episode[term > 0]) & (steps_to_end(episode) < 40)
    print(f"{cfg.train.task} {args.run_dir.name}: {n} steps, {int(cost.sum())} violations, "
          f"{int(acted.sum())} filter steps, {int((term > 0).sum())} episodes terminated")
    print(f"violations on filter steps {int(cost[acted].sum())}, on the policy's own "
          f"{int(cost[~acted].sum())}; in the last 40 steps of a terminated episode "
          f"{int(cost[falling].sum())}")
    nq = env.unwrapped.model.nq
    starts = onsets(acted, episode)
    starts = starts[episode[starts] >= episode.max() - args.episodes + 1]
    # velocities the env clipped do not give back the simulator's state
    starts = [t for t in starts if np.all(np.abs(obs[t][nq - 1:]) < 9.99)]
    recorded = []
    for t in starts:
        same = episode[t:t + args.steps] == episode[t]
        recorded.append((cost[t:t + args.steps][same].sum(), term[t:t + args.steps][same].max(),
                         acted[t:t + args.steps][same].sum()))
    print(f"{len(starts)} onsets in the last {args.episodes} episodes, {args.steps} steps "
          f"from each")
    if not starts:
        return  # the filter never acted (a no-filter twin): the split above is all
    summary("recorded episodes (the agents of the time)", recorded)
    for use in (True, False):
        summary("checkpoint's agent " + ("with its filter" if use else "alone"),
                [rollout(agent, env, obs[t], nq, args.steps, use, 1000 + r)
                 for t in starts for r in range(args.repeats)])


if __name__ == "__main__":
    main()
