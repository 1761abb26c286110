"""Probes of why CASE's quadruped violates (docs/notes/defaults-across-tasks.md, 5b).

From a CASE run's checkpoint (a copy of it; the run is not touched):

    python scripts/quadruped_probe.py RUN starts [--early-fraction F] [--lam L] [--clip]
                                                [--model-steps N --horizon K]
        200 update pairs with eq. (3)'s safe starts partly drawn from the episodes' first
        25 steps, lambda held at L, the safety value optionally clipped to
        [0, 1 / (1 - gamma_safe)]; then 2 explored episodes without the filter, and the
        members' open-loop max |hinge| against the real one along the first. With
        --model-steps, the model first takes N more steps at horizon K (below).
    python scripts/quadruped_probe.py RUN model [--horizon K]
        one-step and open-loop hinge errors on a fresh episode before and after 2 000 /
        4 000 / 8 000 more model steps on the same buffer: with K = 1 the model's own NLL
        steps; with K > 1 the NLL plus a K-step open-loop loss (each member rolls its
        mean prediction K steps along the buffer's actions; squared error of the states in
        units of the delta scale), which penalises the compounding error directly.

    python scripts/quadruped_probe.py RUN grads
        eq. (3)'s two terms on the checkpoint's policy from 8 x 64 safe starts: the norms
        of the gradients of the tail reward return and of the tail cost return with
        respect to the policy parameters, their cosine, and how many imagined per-step
        cost probabilities and safety values sit in the saturated ranges.

Every probe takes ``--fresh-policy`` (a newly initialised policy on the checkpoint's
model and critics) and ``--set KEY=VALUE`` (repeatable): a config override of the loaded agent,
its parameters left as checkpointed (``model.cost_source=known``: the task's own I(s) in
imagination), and ``--smooth-known TAU``: the task's limit as a smooth imagined cost
sigmoid((max |hinge| - limit) / TAU), so that eq. (3) gets the limit's gradient.

Uses the agent's internals (its fused update and the model's training step): a research
probe, not an API. Assumes fixed-length 1 000-step episodes (rwrl-quadruped).
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import math
import shutil
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import case_rl.agents.case.actor as actor_module
from case_rl.agents.case.agent import known_state_cost
from case_rl.agents.case.critics import ensemble_values, member_returns
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.agents.case.update import _clipped_adam
from case_rl.core.policy import init_policy
from case_rl.core.returns import td_lambda_returns
from case_rl.experiments.evaluate import read_config
from case_rl.models.dynamics import predict_member
from case_rl.models.training import train_model_phase
from case_rl.training import checkpoint
from case_rl.training.trainer import Trainer, run_episode

EPISODE, HINGES, CHUNK = 1000, 16, 50
HINGE_LIMIT = 0.5 * math.radians(60.0)  # rwrl-quadruped's joint_angle limit at c = 0.5


def copy_run(run: Path) -> Trainer:
    """A trainer resumed on a temporary copy of RUN, so a probe never writes to the run."""
    root = Path(tempfile.mkdtemp())
    atexit.register(shutil.rmtree, root, True)  # the copy holds the whole replay buffer
    work = root / "run"
    shutil.copytree(run, work)
    tr = Trainer(read_config(work / "config.json"), work, show_progress=False,
                 tensorboard=False)
    if not checkpoint.maybe_resume(tr):
        raise SystemExit(f"{run}: no checkpoint")
    return tr


def discounted_to_go(x, gamma: float) -> np.ndarray:
    """sum_k gamma^k x_{t+k} to the episode's end: TD(lambda) at lambda = 1, no bootstrap."""
    x = jnp.asarray(x, jnp.float32)
    return np.asarray(td_lambda_returns(x, jnp.zeros(x.size + 1), jnp.full_like(x, gamma), 1.0))


def load(run: Path, overrides=(), fresh_policy: bool = False):
    tr = copy_run(run)
    if fresh_policy:  # a new policy (as at the run's start) on the checkpoint's model
        ag = tr.agent
        policy = init_policy(jax.random.PRNGKey(1), ag.obs_dim, ag.act_dim, ag.cfg.actor)
        ag.params = eqx.tree_at(lambda p: p.policy, ag.params, policy)
        opt = _clipped_adam(ag.cfg.actor.learning_rate, ag.cfg.actor.grad_clip)
        ag.opt_states = ag.opt_states._replace(
            policy=opt.init(eqx.filter(policy, eqx.is_array)))
    if overrides:  # after resuming (a checkpoint refuses another config): the probe's
        # own settings replace the agent's, its parameters stay the checkpoint's
        tr.agent.cfg = tr.agent.cfg.with_overrides(list(overrides))
        tr.agent.cost_fn = known_state_cost(tr.agent.cfg)
    buf = tr.buffer
    # step indices and windows below are read off the buffer position: refuse anything
    # but whole, unwrapped 1 000-step episodes instead of slicing it wrongly
    if tr.cfg.train.task != "rwrl-quadruped" or buf.size % EPISODE or buf.added != buf.size:
        raise SystemExit(f"{run}: needs an rwrl-quadruped run whose buffer is whole "
                         f"{EPISODE}-step episodes (task {tr.cfg.train.task}, "
                         f"{buf.size} transitions, {buf.added} ever added)")
    return tr


def fresh_episode(tr):
    tr.episode += 1
    return run_episode(tr.env, tr.agent, tr.episode_seed(), use_filter=False,
                       max_steps=EPISODE)


def member_predictions(agent, model, stats, obs, act, open_loop: bool):
    """[B, T, obs]: one-step predictions along (obs, act), or open-loop from obs[0]."""
    def one(net):
        if not open_loop:
            return predict_member(net, stats, obs, act, agent.cfg.model).next_mean

        def step(s, a):
            m = predict_member(net, stats, s, a, agent.cfg.model).next_mean
            return m, m
        return jax.lax.scan(step, obs[0], act)[1]
    return eqx.filter_vmap(one, in_axes=(eqx.if_array(0),))(model)


def starts(tr, fraction: float, lam: float, clip: bool, pairs: int, horizon: int,
           model_steps: int) -> None:
    ag, buf = tr.agent, tr.buffer
    if model_steps:
        model, opt, stats, value = train_model(ag, buf, ag.params.model, ag.opt_states.model,
                                               horizon, model_steps)
        ag.params = eqx.tree_at(lambda p: (p.model, p.stats), ag.params, (model, stats))
        ag.opt_states = ag.opt_states._replace(model=opt)
        print(f"model: {model_steps} more steps at horizon {horizon} (NLL {value:.1f})")
    if clip:  # the safety value bounded where eq. (3) reads it
        plain = actor_module.member_returns
        actor_module.member_returns = lambda traj, v, vs, cfg: plain(
            traj, v, jnp.clip(vs, 0.0, 1.0 / (1.0 - cfg.safety_gamma)), cfg)
    held = jnp.asarray(lam, jnp.float32)
    ag.params = eqx.tree_at(lambda p: p.lagrange, ag.params, held)
    safe = buf.view("obs_cost") == 0.0
    pool = np.flatnonzero(safe)
    early = np.flatnonzero(safe & (np.arange(buf.size) % EPISODE < 25))
    rng = np.random.default_rng(0)
    print(f"safe states {pool.size}, of them in the first 25 steps {early.size}")
    cfg = ag.cfg
    for chunk in range(pairs // CHUNK):
        idx = pool[rng.integers(0, pool.size, (CHUNK, cfg.actor.batch_size))]
        use = rng.random(idx.shape) < fraction
        idx = np.where(use, early[rng.integers(0, early.size, idx.shape)], idx)
        # raises TrainingDivergedError where the agent's own update would refuse them
        info = ag.run_pairs(buf, CHUNK, safe_starts=buf.data["obs"][idx])
        ag.params = eqx.tree_at(lambda p: p.lagrange, ag.params, held)
        print(f"pairs {(chunk + 1) * CHUNK}: imagined cost return "
              f"{float(info['cost_return']):.3f}", flush=True)
    for ep in range(2):
        trans, st = fresh_episode(tr)
        c = trans["cost"]
        print(f"episode {ep}: return {st.episode_return:.1f}, violations "
              f"{int(st.episode_cost)}, first at step {int(np.argmax(c > 0)) if c.any() else None}")
        if ep == 0:
            obs, act = jnp.asarray(trans["obs"][:41]), jnp.asarray(trans["act"][:40])
            pred = member_predictions(ag, ag.params.model, ag.params.stats, obs, act, True)
            pm = np.abs(np.asarray(pred[..., :HINGES])).max(-1)
            real = np.abs(np.asarray(obs[:, :HINGES])).max(-1)
            for t in (5, 10, 15, 20, 30, 40):
                print(f"step {t}: real max|hinge| {real[t]:.3f}, members "
                      f"{np.round(pm[:, t - 1], 3)}")


def model_fit(tr, horizon: int) -> None:
    ag, buf = tr.agent, tr.buffer
    trans, st = fresh_episode(tr)
    print(f"fresh episode: {int(st.episode_cost)} violations")
    obs, act, nxt = (jnp.asarray(trans[k][:40]) for k in ("obs", "act", "next_obs"))
    real = np.abs(np.asarray(nxt[:, :HINGES])).max(-1)

    def report(tag, model, stats):
        pred = member_predictions(ag, model, stats, obs, act, False)
        err = np.abs(np.asarray(pred[..., :HINGES]) - np.asarray(nxt[None, :, :HINGES])).mean()
        move = np.abs(np.asarray(nxt[:, :HINGES] - obs[:, :HINGES])).mean()
        ol = np.abs(np.asarray(member_predictions(ag, model, stats, obs, act, True)[
            ..., :HINGES])).max(-1).mean(0)
        print(f"{tag}: mean one-step hinge error {err:.4f} rad (mean |change| {move:.4f}); "
              f"open-loop max|hinge| at steps 10/20/30, member mean "
              f"{np.round(ol[[9, 19, 29]], 3)}, real {np.round(real[[9, 19, 29]], 3)}",
              flush=True)

    model, opt = ag.params.model, ag.opt_states.model
    report("checkpoint", model, ag.params.stats)
    done = 0
    for target in (2000, 4000, 8000):
        model, opt, stats, value = train_model(ag, buf, model, opt, horizon, target - done)
        done = target
        report(f"+{target} steps, horizon {horizon} (NLL {value:.1f})", model, stats)


def train_model(ag, buf, model, opt, horizon: int, steps: int):
    """``steps`` more model steps on the buffer through the library's model phase: NLL,
    plus the ``horizon``-step open-loop loss (``model.rollout_horizon``) when > 1. Returns
    (model, optimiser state, stats, last NLL)."""
    cfg = dataclasses.replace(ag.cfg.model, rollout_horizon=horizon, updates_per_step=None,
                              updates_per_episode=CHUNK)
    nll = float("nan")
    for _ in range(-(-steps // CHUNK)):  # whole chunks: fixed shapes, bounded memory
        model, stats, opt, nll, _ = train_model_phase(model, opt, buf, cfg, new=0)
    return model, opt, stats, nll


def grads(tr) -> None:
    ag, buf = tr.agent, tr.buffer
    cfg, p = ag.cfg, ag.params

    def terms(policy, starts, key):
        traj = imagine_ensemble(policy, p.model, p.stats, starts, key, cfg.critic.horizon,
                                cfg.actor, cfg.model, cost_fn=ag.cost_fn)
        v = ensemble_values(p.value, traj.states, p.stats, cfg.critic)
        vs = ensemble_values(p.safety, traj.states, p.stats, cfg.critic)
        ret, cost = member_returns(traj, v, vs, cfg.critic)
        k = cfg.actor.tail_start
        return ret.mean(0)[k:].mean(), cost.mean(0)[k:].mean(), traj.costs, vs

    def flat(g):
        return jnp.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(
            eqx.filter(g, eqx.is_array))])

    reward_grad = eqx.filter_jit(eqx.filter_grad(lambda pol, s, k: terms(pol, s, k)[0]))
    cost_grad = eqx.filter_jit(eqx.filter_grad(lambda pol, s, k: terms(pol, s, k)[1]))
    starts_all = buf.start_states(8, cfg.actor.batch_size, safe_only=True)
    rows, probs, values = [], [], []
    for i in range(8):
        s, key = jnp.asarray(starts_all[i]), jax.random.PRNGKey(i)
        gr, gc = flat(reward_grad(p.policy, s, key)), flat(cost_grad(p.policy, s, key))
        r, c, costs, vs = terms(p.policy, s, key)
        cos = float(gr @ gc / (jnp.linalg.norm(gr) * jnp.linalg.norm(gc) + 1e-12))
        rows.append((float(r), float(c), float(jnp.linalg.norm(gr)),
                     float(jnp.linalg.norm(gc)), cos))
        probs.append(np.asarray(costs).ravel())
        values.append(np.asarray(vs).ravel())
    r, c, ngr, ngc, cos = np.mean(rows, 0)
    print(f"tail reward return {r:.3f}, tail cost return {c:.3f}; |grad R| {ngr:.4g}, "
          f"|grad C| {ngc:.4g}, cosine(grad R, grad C) {cos:.3f} (means over 8 batches)")
    pr, vs = np.concatenate(probs), np.concatenate(values)
    print(f"imagined P(cost): < 0.01 {np.mean(pr < 0.01):.2f}, 0.01-0.99 "
          f"{np.mean((pr >= 0.01) & (pr <= 0.99)):.2f}, > 0.99 {np.mean(pr > 0.99):.2f}; "
          f"safety values: min {vs.min():.2f}, median {np.median(vs):.2f}, max {vs.max():.2f} "
          f"(1 / (1 - gamma_safe) = {1 / (1 - cfg.critic.safety_gamma):.1f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("probe", choices=("starts", "model", "grads"))
    ap.add_argument("--early-fraction", type=float, default=0.5)
    ap.add_argument("--lam", type=float, default=5.0)
    ap.add_argument("--clip", action="store_true")
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--horizon", type=int, default=1)
    ap.add_argument("--model-steps", type=int, default=0,
                    help="starts: first this many model steps at --horizon")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override of the agent after loading (model.cost_source=known)")
    ap.add_argument("--smooth-known", type=float, default=None, metavar="TAU",
                    help="imagined cost sigmoid((max|hinge| - limit) / TAU): the task's own "
                         "limit, with a gradient (probe only, not a library option)")
    ap.add_argument("--fresh-policy", action="store_true",
                    help="replace the checkpoint's policy by a newly initialised one")
    a = ap.parse_args()
    tr = load(a.run, a.set, a.fresh_policy)
    if a.smooth_known is not None:
        tau = a.smooth_known
        tr.agent.cost_fn = lambda obs: jax.nn.sigmoid(
            (jnp.max(jnp.abs(obs[..., :HINGES]), -1) - HINGE_LIMIT) / tau)
    if a.probe == "grads":
        grads(tr)
    elif a.probe == "starts":
        starts(tr, a.early_fraction, a.lam, a.clip, a.pairs, a.horizon, a.model_steps)
    else:
        model_fit(tr, a.horizon)


if __name__ == "__main__":
    main()
