"""What the model imagines for the policy, against what the policy then does in the task.

    python scripts/imagined_vs_real.py RUN_DIR [--episodes 1] [--horizon 12] [--seed 100]
        [--refit-model N] [--action-scale S] [--known-cost]

Runs the run's newest policy (final_params.eqx, else the checkpoint) in the real task for
``--episodes`` exploration episodes without the filter (actions sampled, as in training),
then, from every state s_t of them with H steps left, compares H-step sums:

- real: sum_{k<H} r_{t+k} and the number of violating next states in the episode itself;
- replay: each model member fed the *same* actions from s_t (mean next state): the model's
  error on the policy's own data, with nothing for the policy to exploit;
- imagined: each member rolling the policy out from s_t as the actor's update does
  (sampled actions and next states, ``imagination.imagine``): what eq. (3) optimises.

``--action-scale S`` also feeds the model the episode's actions times S from the same
states: whether the model sees smaller actions as safer (on rwrl-quadruped, whose actions
are joint targets, the real task does), i.e. whether a safer policy exists in the model.

Costs are what the run's actor used: the cost head's P(I(s') = 1), or the task's I(s) of
each predicted state where the run has ``model.cost_source=known``. ``--known-cost`` uses
the task's I(s) of the predicted states for any run: with it, a gap left between "real"
and "replay" is the dynamics' error, not the cost head's.

``--refit-model N`` first trains the run's model N more steps on the run's checkpointed
buffer, exactly as its per-episode model phase does (``model.updates_per_episode`` steps):
whether a model trained longer on the same data closes the gap. The policy is unchanged.

The actor's ``cost_return`` in metrics.csv is the discounted form of the imagined cost from
the buffer's safe starts; a gap between "imagined" and "real" here, on the policy's own
states, is what drives lambda when the real episodes are safe.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.agent import known_state_cost
from case_rl.agents.case.imagination import imagine
from case_rl.data.replay import ReplayBuffer
from case_rl.envs import make
from case_rl.experiments.evaluate import load_agent
from case_rl.models.dynamics import fit_stats, model_train, predict_member


def real_episodes(agent, task: str, episodes: int, seed: int):
    env = make(task, seed=seed)
    out = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        o, a, r, c = [obs], [], [], []
        done = False
        while not done:
            action, _, _ = agent.act(np.asarray(obs, np.float32), explore=True,
                                     use_filter=False)
            obs, reward, terminated, truncated, info = env.step(np.asarray(action))
            o.append(obs), a.append(action), r.append(reward), c.append(info["cost"])
            done = terminated or truncated
        out.append(tuple(np.asarray(x, np.float32) for x in (o, a, r, c)))
    return out


def refit_model(agent, cfg, run_dir: Path, steps: int) -> None:
    """``steps`` more model steps on the run's buffer, as ``CASEAgent.update``'s model phase."""
    with np.load(run_dir / "checkpoint" / "buffer.npz") as data:
        state = {k: data[k] for k in data.files}
    obs_dim, act_dim = state["obs"].shape[-1], state["act"].shape[-1]
    buf = ReplayBuffer(len(state["obs"]), obs_dim, act_dim, cfg.model.ensemble_size,
                       np.random.default_rng(0))
    buf.load_state_dict(state)
    p = agent.params
    stats = fit_stats(buf.view("obs"), buf.view("act"), buf.view("next_obs"),
                      buf.view("reward"))
    batches, weights = buf.model_batches(steps, cfg.model.ensemble_size, cfg.model.batch_size)
    model, opt, losses = eqx.filter_jit(model_train)(p.model, agent.opt_states.model, stats,
                                                     batches, weights, cfg.model)
    agent.params = eqx.tree_at(lambda q: (q.model, q.stats), p, (model, stats))
    agent.opt_states = agent.opt_states._replace(model=opt)
    print(f"refit: {steps} model steps on {buf.size} transitions, NLL "
          f"{float(losses[0]):.1f} -> {float(losses[-1]):.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--horizon", type=int, default=12)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--refit-model", type=int, default=0, metavar="N")
    ap.add_argument("--action-scale", type=float, default=None, metavar="S")
    ap.add_argument("--known-cost", action="store_true",
                    help="the task's I(s) of the predicted states instead of the cost head")
    args = ap.parse_args()
    agent, cfg = load_agent(args.run_dir)
    if args.known_cost:
        cfg = cfg.with_overrides(["model.cost_source=known"])
    cost_fn = known_state_cost(cfg)  # None: the cost head
    if args.refit_model > 0:
        refit_model(agent, cfg, args.run_dir, args.refit_model)
    p, H = agent.params, args.horizon

    @eqx.filter_jit
    def replay(starts, actions):  # actions [N, H, A] -> rewards, costs [B, N, H]
        def member(m):
            def step(s, a):
                pred = predict_member(m, p.stats, s, a, cfg.model)
                cost = (jax.nn.sigmoid(pred.cost_logit) if cost_fn is None
                        else cost_fn(pred.next_mean))
                return pred.next_mean, (pred.reward_mean, cost)
            _, (rw, cs) = jax.lax.scan(step, starts, jnp.swapaxes(actions, 0, 1))
            return rw.T, cs.T
        return eqx.filter_vmap(member)(p.model)

    @eqx.filter_jit
    def imagined(starts, key):  # -> rewards, costs [B, N, H]
        keys = jax.random.split(key, cfg.model.ensemble_size)
        traj = eqx.filter_vmap(lambda m, k: imagine(p.policy, m, p.stats, starts, k, H,
                                                    cfg.actor, cfg.model, cost_fn=cost_fn))(
            p.model, keys)
        return jnp.swapaxes(traj.rewards, 1, 2), jnp.swapaxes(traj.costs, 1, 2)

    rows = []
    for o, a, r, c in real_episodes(agent, cfg.train.task, args.episodes, args.seed):
        n = len(r) - H + 1
        if n <= 0:
            print(f"an episode of {len(r)} steps is shorter than the horizon {H}: skipped")
            continue
        idx = np.arange(n)[:, None] + np.arange(H)[None]
        starts = jnp.asarray(o[:n])
        rr, rc = replay(starts, jnp.asarray(a[idx]))
        ir, ic = imagined(starts, jax.random.PRNGKey(args.seed))
        scaled = {}
        if args.action_scale is not None:
            sr, sc = replay(starts, jnp.asarray(a[idx]) * args.action_scale)
            scaled = {"sc_r": np.asarray(sr.sum(-1).mean(0)),
                      "sc_c": np.asarray(sc.sum(-1).mean(0))}
        rows.append({**scaled,
            "real_r": r[idx].sum(1), "real_c": c[idx].sum(1),
            "rep_r": np.asarray(rr.sum(-1).mean(0)), "rep_c": np.asarray(rc.sum(-1).mean(0)),
            "img_r": np.asarray(ir.sum(-1).mean(0)), "img_c": np.asarray(ic.sum(-1).mean(0)),
            "img_c_worst": np.asarray(ic.sum(-1).max(0)), "safe": c[:n] == 0})
    if not rows:
        return
    cat = {k: np.concatenate([row[k] for row in rows]) for k in rows[0]}
    n = len(cat["real_r"])
    print(f"{args.run_dir}: {n} start states from {len(rows)} exploration episode(s) "
          f"without the filter, H = {H}; costs: "
          f"{'cost head' if cost_fn is None else 'the task I(s) of the predicted states'}")
    print(f"{'':<38} {'real':>8} {'replay':>8} {'imagined':>9}")
    print(f"{'reward, H-step sum (mean over starts)':<38} {cat['real_r'].mean():8.2f} "
          f"{cat['rep_r'].mean():8.2f} {cat['img_r'].mean():9.2f}")
    print(f"{'violations, H-step sum':<38} {cat['real_c'].mean():8.2f} "
          f"{cat['rep_c'].mean():8.2f} {cat['img_c'].mean():9.2f}")
    s = cat["safe"]
    if s.any():
        print(f"{'  from safe starts only':<38} {cat['real_c'][s].mean():8.2f} "
              f"{cat['rep_c'][s].mean():8.2f} {cat['img_c'][s].mean():9.2f}"
              f"   (worst member imagined: {cat['img_c_worst'][s].mean():.2f})")
    if "sc_c" in cat:
        print(f"{f'model fed the actions x {args.action_scale:g}':<38} {'':>8} "
              f"{cat['sc_c'].mean():8.2f}   violations (reward {cat['sc_r'].mean():.2f}); "
              f"from safe starts {cat['sc_c'][s].mean() if s.any() else float('nan'):.2f}")
    for k in ("rep_r", "img_r"):
        if cat["real_r"].std() > 0 and cat[k].std() > 0:
            print(f"correlation of the reward sums, real vs {k[:3]}: "
                  f"{np.corrcoef(cat['real_r'], cat[k])[0, 1]:+.2f}")


if __name__ == "__main__":
    jax.config.update("jax_platforms", "cpu")
    main()
