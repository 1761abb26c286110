"""Does CASE's model predict what its policy does on the real task? (defaults-across-tasks.md, 40).

    python scripts/real_rollout_probe.py RUN [--steps 300] [--seed 123]

RUN is a CASE run directory with a checkpoint. Its policy (sampled, as in exploration,
no filter) acts on the real task for up to ``--steps`` steps. From every third real
state of that episode the ensemble predicts H steps (the critic's horizon) twice: open
loop with the real actions, and closed loop with the policy acting on the model's own
states (the actor's imagined rollout, with mean next states). Printed by step: the real
reward, both predictions, with the members' disagreement (their std) on the reward and
the next state, and the open loop's next-state error. Then the value critic against what
the buffer's episodes realised: the members' mean V(s) and the discounted reward-to-go
(gamma of the critic) at each episode's states that have at least 300 steps ahead (the
first state of a shorter episode). V is the current policy's value and the episodes are
older policies', so only the last episodes compare.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.critics import ensemble_values
from case_rl.core.policy import policy_sample
from case_rl.envs import make
from case_rl.experiments.evaluate import load_agent
from case_rl.models.dynamics import predict_member
from case_rl.training.checkpoint import find

sys.path.insert(0, str(Path(__file__).parent))
from quadruped_probe import discounted_to_go  # noqa: E402  (a sibling script)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()
    agent, cfg = load_agent(args.run)
    p = agent.params
    env = make(cfg.train.task, seed=args.seed)
    o, _ = env.reset(seed=args.seed)
    sample = jax.jit(lambda s, k: policy_sample(p.policy, s, k, cfg.actor, p.stats)[0])
    key, states, actions, rewards = jax.random.PRNGKey(5), [o], [], []
    for _ in range(args.steps):
        key, k = jax.random.split(key)
        a = np.asarray(sample(jnp.asarray(o[None], jnp.float32), k))[0]
        o, r, terminated, truncated, _ = env.step(a)
        states.append(o)
        actions.append(a)
        rewards.append(r)
        if terminated or truncated:
            break
    s_real, a_real = np.array(states, np.float32), np.array(actions, np.float32)
    r_real = np.array(rewards)
    t, K = len(a_real), cfg.critic.horizon
    print(f"real episode: {t} steps, reward {r_real.mean():.2f} a step, mean sum a^2 "
          f"{(a_real ** 2).sum(1).mean():.2f}")
    if t <= K:
        raise SystemExit(f"the episode ended after {t} steps, too short for {K}-step windows")
    starts = np.arange(0, t - K, 3)
    s0 = jnp.asarray(s_real[starts])
    acts = jnp.asarray(np.stack([a_real[starts + k] for k in range(K)]))
    members = cfg.model.ensemble_size
    delta_std = np.asarray(p.stats.delta_std)
    real_next = np.stack([s_real[starts + k + 1] for k in range(K)])
    for closed in (False, True):
        def roll(net, key, closed=closed):
            def step(s, xs):
                k, a = xs
                if closed:
                    a = policy_sample(p.policy, s, k, cfg.actor, p.stats)[0]
                pred = predict_member(net, p.stats, s, a, cfg.model)
                return pred.next_mean, (pred.next_mean, pred.reward_mean)
            return jax.lax.scan(step, s0, (jax.random.split(key, K), acts))[1]
        nxt, r = eqx.filter_vmap(roll, in_axes=(eqx.if_array(0), 0))(
            p.model, jax.random.split(jax.random.PRNGKey(0), members))
        nxt, r = np.asarray(nxt), np.asarray(r)  # [B, K, starts, ...]
        name = "closed loop (the policy on the model's states)" if closed else \
            "open loop (the real actions)"
        rows = {f"model reward, {name}": r.mean((0, 2)),
                "  members' disagreement (std over members), reward": r.std(0).mean(-1),
                "  members' disagreement, next state / delta std":
                    (nxt.std(0) / delta_std).mean((-1, -2))}
        if not closed:
            rows["  error of the members' mean, next state / delta std"] = \
                (np.abs(nxt.mean(0) - real_next) / delta_std).mean((-1, -2))
        for label, values in rows.items():
            print(f"  {label:62s}: " + " ".join(f"{x:5.2f}" for x in values))
    print(f"  real reward{'':53s}: " + " ".join(f"{r_real[starts + k].mean():5.2f}"
                                                for k in range(K)))

    d = np.load(find(Path(args.run)) / "buffer.npz")
    n = int(d["size"])
    obs, rew, ep = d["obs"][:n], d["reward"][:n], d["episode"][:n]
    gamma = cfg.critic.gamma
    for e in np.unique(ep)[-3:]:
        rows = np.where(ep == e)[0]
        to_go = discounted_to_go(rew[rows], gamma)  # an episode ends at its last row
        s = jnp.broadcast_to(jnp.asarray(obs[rows]), (members, len(rows), obs.shape[1]))
        v = np.asarray(ensemble_values(p.value, s, p.stats, cfg.critic)).mean(0)
        head = slice(0, max(1, len(rows) - 300))
        print(f"episode {int(e) + 1} ({len(rows)} steps): V {v[head].mean():8.2f}, realised "
              f"discounted reward-to-go {to_go[head].mean():8.2f}")


if __name__ == "__main__":
    main()
