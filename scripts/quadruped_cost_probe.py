"""Where CASE's imagined quadruped cost falls short (docs/notes/defaults-across-tasks.md, 8).

From a copy of an rwrl-quadruped CASE run's checkpoint (see scripts/quadruped_probe.py):

    python scripts/quadruped_cost_probe.py RUN calibrate
        one explored episode without the filter; at its states the real discounted
        cost-to-go against the safety critic's members, the cost head's one-step P(cost)
        against the real I(s_{t+1}), and the policy's imagined rollouts from those states
        (per-step imagined cost, the TD(lambda) C(s_t) that eq. (3) reads).
    python scripts/quadruped_cost_probe.py RUN classifier [--model-steps N]
        how the learned cost generalises to the next episode: the checkpoint's cost head,
        the head after N more NLL steps on the same buffer, and separately trained
        classifiers (2 x 200 softsign, of the next state or of (s, a)), each scored on the
        buffer and on held-out data (an explored episode of the policy, no filter, and an
        episode of uniform actions in [-0.5, 0.5]); the largest P over 7 bootstrapped
        classifiers of s' with randomised priors (scale 0, 3, 10), the pessimistic reading;
        and which hinge violates in each of the buffer's episodes and the held-out one.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from quadruped_probe import HINGES, discounted_to_go, fresh_episode, load

from case_rl.agents.case.critics import ensemble_values, member_returns
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.models.dynamics import normalise_obs, predict_member
from case_rl.models.networks import apply_mlp, make_mlp
from case_rl.models.training import _model_train

FIELDS = ("obs", "act", "cost", "next_obs")
def calibrate(tr, starts_at=(0, 2, 4, 6, 8, 12, 16, 24, 50, 200)) -> None:
    """Where eq. (3)'s imagined cost falls short of the real one, on the policy's own states.

    One explored episode (no filter); at real states s_t: the real gamma_safe-discounted
    cost-to-go G_t (the rest of the episode), the safety critic's members at s_t, the cost
    head's one-step P(I(s_{t+1})) against the real I(s_{t+1}), and rollouts of the same
    policy from s_t through every member: per-step imagined cost against the real one, and
    the imagined TD(lambda) C(s_t) that eq. (3) and the critic's targets use."""
    ag = tr.agent
    cfg, p = ag.cfg, ag.params
    trans, st = fresh_episode(tr)
    g, h = cfg.critic.safety_gamma, cfg.critic.horizon
    obs, act = jnp.asarray(trans["obs"]), jnp.asarray(trans["act"])
    state_cost = np.asarray(trans["obs_cost"], np.float64)  # I(s_t)
    real_g = discounted_to_go(state_cost, g)
    print(f"episode: return {st.episode_return:.1f}, violations {int(st.episode_cost)}, "
          f"first at step {int(np.argmax(state_cost > 0))}")
    vs_real = np.asarray(ensemble_values(
        p.safety, jnp.broadcast_to(obs, (cfg.model.ensemble_size,) + obs.shape), p.stats,
        cfg.critic))  # [B, T]
    one = eqx.filter_vmap(lambda n: predict_member(n, p.stats, obs, act, cfg.model).cost_logit,
                          in_axes=(eqx.if_array(0),))(p.model)
    p1 = np.asarray(jax.nn.sigmoid(one)).mean(0)  # [T]
    nxt = np.asarray(trans["cost"], np.float64)
    for name, m in (("safe s_t+1", nxt == 0), ("violating s_t+1", nxt == 1)):
        if m.any():
            print(f"cost head, one step on the episode ({name}, {int(m.sum())}): mean P "
                  f"{p1[m].mean():.3f}")
    print("t | real G_t | safety critic at s_t (mean, min-max over members) | imagined "
          "TD(lambda) C(s_t) (mean, min-max) | imagined per-step P(cost) j=0..h-1 (mean "
          "over members and 64 samples) | real I(s_t+j+1)")
    for t in starts_at:
        s0 = jnp.broadcast_to(obs[t], (64, obs.shape[1]))
        s_cost = jnp.full((64,), state_cost[t], jnp.float32)
        traj = imagine_ensemble(p.policy, p.model, p.stats, s0, jax.random.PRNGKey(t), h,
                                cfg.actor, cfg.model, start_costs=s_cost, cost_fn=ag.cost_fn)
        v = ensemble_values(p.value, traj.states, p.stats, cfg.critic)
        vs = ensemble_values(p.safety, traj.states, p.stats, cfg.critic)
        _, cret = member_returns(traj, v, vs, cfg.critic)
        c0 = np.asarray(cret[:, 0]).mean(-1)  # [B]
        pc = np.asarray(traj.costs).mean((0, 2))  # [h]
        print(f"{t} | {real_g[t]:.2f} | {vs_real[:, t].mean():.2f} ({vs_real[:, t].min():.2f}"
              f"-{vs_real[:, t].max():.2f}) | {c0.mean():.2f} ({c0.min():.2f}-{c0.max():.2f})"
              f" | {np.round(pc, 2)} | {nxt[t:t + h].astype(int)}")
        if t == 0:  # the imagined states' safety values against the real path's
            vh = np.asarray(vs).mean((0, 2))
            print(f"   safety critic along the imagined path j=0..h: {np.round(vh, 2)}; "
                  f"along the real path: {np.round(vs_real.mean(0)[:h + 1], 2)}")


def auc(y, p) -> float:
    """Area under the ROC curve (the rank statistic; ties are rare for real-valued P)."""
    rank = np.empty(len(p))
    rank[np.argsort(p)] = np.arange(len(p))
    n1 = int(y.sum())
    return float((rank[y == 1].sum() - n1 * (n1 - 1) / 2) / (n1 * (len(y) - n1)))


def uniform_episode(env, seed: int, scale: float = 0.5) -> dict:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = {k: [] for k in FIELDS}
    for _ in range(1000):
        a = rng.uniform(-scale, scale, env.action_space.shape).astype(np.float32)
        nxt, _, _, _, info = env.step(a)
        for k, v in zip(FIELDS, (obs, a, info["cost"], nxt)):
            rows[k].append(v)
        obs = nxt
    return {k: np.asarray(v, np.float32) for k, v in rows.items()}


def own_classifier(inputs, data: dict, steps: int, seed: int = 0, prior_scale: float = 0.0,
                   bootstrap: bool = False):
    """A 2 x 200 softsign classifier of I(s') by BCE (adam 1e-3, batch 256). With
    ``prior_scale`` beta its logit is f(x) + beta p(x), p a fixed random network of the same
    shape (a randomised prior, Osband et al. 2018); ``bootstrap`` resamples the data."""
    x, y = inputs(data), jnp.asarray(data["cost"])
    mlp = make_mlp(jax.random.PRNGKey(seed), x.shape[1], 1, 200, 2, "softsign")
    prior = make_mlp(jax.random.PRNGKey(1000 + seed), x.shape[1], 1, 200, 2, "softsign")

    def logit(m, xx):
        return apply_mlp(m, xx)[:, 0] + prior_scale * apply_mlp(prior, xx)[:, 0]

    opt = optax.adam(1e-3)
    state = opt.init(eqx.filter(mlp, eqx.is_array))

    @eqx.filter_jit
    def step(mlp, state, idx):
        def loss(m):
            return optax.sigmoid_binary_cross_entropy(logit(m, x[idx]), y[idx]).mean()
        grads = eqx.filter_grad(loss)(mlp)
        updates, state = opt.update(grads, state, eqx.filter(mlp, eqx.is_array))
        return eqx.apply_updates(mlp, updates), state

    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(y), len(y)) if bootstrap else np.arange(len(y))
    for _ in range(steps):
        mlp, state = step(mlp, state, jnp.asarray(rows[rng.integers(0, len(y), 256)]))
    return lambda d: jax.nn.sigmoid(logit(mlp, inputs(d)))


def classifier(tr, model_steps: int) -> None:
    ag, buf = tr.agent, tr.buffer
    p, cfg = ag.params, ag.cfg
    data = {k: buf.data[k][:buf.size] for k in FIELDS}
    policy_ep = {k: fresh_episode(tr)[0][k] for k in FIELDS}
    uniform = uniform_episode(tr.env, seed=123)
    sets = {"buffer": data, "next episode (policy)": policy_ep,
            "uniform actions": uniform}
    print(f"cost rate: buffer {data['cost'].mean():.3f}, policy's next episode "
          f"{policy_ep['cost'].mean():.3f}, uniform actions {uniform['cost'].mean():.3f}")
    for e in range(buf.size // 1000):
        rows = slice(e * 1000, (e + 1) * 1000)
        h = np.abs(data["next_obs"][rows, :HINGES])
        print(f"buffer episode {e + 1}: violations {int(data['cost'][rows].sum())}, the "
              f"largest hinge per step (counts by hinge) "
              f"{np.bincount(h.argmax(1), minlength=HINGES)}")
    h = np.abs(policy_ep["next_obs"][:, :HINGES])
    print(f"next episode: violations {int(policy_ep['cost'].sum())}, the largest hinge "
          f"{np.bincount(h.argmax(1), minlength=HINGES)}")

    def head(model):
        def prob(d):
            logits = eqx.filter_vmap(lambda m: predict_member(
                m, p.stats, jnp.asarray(d["obs"]), jnp.asarray(d["act"]), cfg.model).cost_logit,
                in_axes=(eqx.if_array(0),))(model)
            return jax.nn.sigmoid(logits).mean(0)
        return prob

    def report(name, prob):
        for tag, d in sets.items():
            pr, y = np.asarray(prob(d)), d["cost"].astype(int)
            bad = pr[y == 1].mean() if y.any() else np.nan
            safe = pr[y == 0].mean() if (y == 0).any() else np.nan
            line = f"{name:32s} {tag:24s} mean P: violating {bad:.3f}, safe {safe:.3f}"
            if 0 < y.sum() < len(y):
                line += f", AUC {auc(y, pr):.3f}"
            print(line, flush=True)

    report("checkpoint's cost head", head(p.model))
    model, opt = p.model, ag.opt_states.model
    for _ in range(model_steps // 50):
        batches, w = buf.model_batches(50, cfg.model.ensemble_size, cfg.model.batch_size)
        model, opt, _ = _model_train(model, opt, p.stats, batches, w, cfg.model, None)
    report(f"head after {model_steps} more steps", head(model))
    next_state = lambda d: normalise_obs(p.stats, jnp.asarray(d["next_obs"]))  # noqa: E731
    state_action = lambda d: (jnp.concatenate(  # noqa: E731
        [jnp.asarray(d["obs"]), jnp.asarray(d["act"])], -1) - p.stats.in_mean) / p.stats.in_std
    for steps in (1000, 5000):
        report(f"own classifier of s', {steps}", own_classifier(next_state, data, steps))
        report(f"own classifier of (s,a), {steps}", own_classifier(state_action, data, steps))
    for beta in (0.0, 3.0, 10.0):  # would members disagree on the unseen fold?
        members = [own_classifier(next_state, data, 1000, seed, beta, bootstrap=True)
                   for seed in range(cfg.model.ensemble_size)]
        report(f"max of {len(members)} bootstrapped s' clf, prior {beta:g}",
               lambda d, ms=members: jnp.max(jnp.stack([m(d) for m in ms]), 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("probe", choices=("calibrate", "classifier"))
    ap.add_argument("--model-steps", type=int, default=3000)
    a = ap.parse_args()
    tr = load(a.run)
    calibrate(tr) if a.probe == "calibrate" else classifier(tr, a.model_steps)


if __name__ == "__main__":
    main()
