"""Is CASE's actor short of updates? More update pairs on a checkpoint's own data.

    python scripts/update_probe.py RUN [--pairs N] [--every K] [--episodes E] [--set KEY=VALUE]
                                   [--calibrate] [--states TRACE.json]

From a copy of RUN's checkpoint (the run is not touched): N more critic / actor+lambda update
pairs (the agent's own fused update, the model and the replay buffer held fixed), and every K
pairs E explored episodes without the filter: their return and violations against the
checkpoint's. If the return climbs on the same data, the run's update budget
(``train.updates_per_episode``) limits its learning. ``--states`` (an episode traced by
scripts/trace_filter_episode.py --out) also prints, every K pairs, each safety-critic
member's mean value on that episode's states and the share of them on which the worst
member reads at least eps_safe. A research probe, not an API.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from quadruped_probe import copy_run, discounted_to_go

from case_rl.agents.case.critics import ensemble_values
from case_rl.models.dynamics import predict_member
from case_rl.training.trainer import run_episode

CHUNK = 50


def load(run: Path, overrides=()):
    tr = copy_run(run)
    if overrides:  # after resuming: the probe's settings, the checkpoint's parameters
        tr.agent.cfg = tr.agent.cfg.with_overrides(list(overrides))
    return tr


def explore(tr, episodes: int) -> str:
    rows = []
    for _ in range(episodes):
        tr.episode += 1
        _, st = run_episode(tr.env, tr.agent, tr.episode_seed(), use_filter=False)
        rows.append(f"{st.episode_return:.0f} / {int(st.episode_cost)} / {st.episode_length}")
    return ", ".join(rows)


def calibrate(tr) -> None:
    """The reward head and the value critic on the policy's own next episode."""
    ag = tr.agent
    cfg, p = ag.cfg, ag.params
    tr.episode += 1
    trans, st = run_episode(tr.env, ag, tr.episode_seed(), use_filter=False)
    obs, act = jnp.asarray(trans["obs"]), jnp.asarray(trans["act"])
    reward = np.asarray(trans["reward"], np.float64)
    pred = eqx.filter_vmap(lambda m: predict_member(m, p.stats, obs, act, cfg.model)
                           .reward_mean, in_axes=(eqx.if_array(0),))(p.model)
    pred = np.asarray(pred).mean(0)
    togo = discounted_to_go(reward, cfg.critic.gamma)  # truncated at the episode's end
    v = np.asarray(ensemble_values(p.value, jnp.broadcast_to(
        obs, (cfg.model.ensemble_size,) + obs.shape), p.stats, cfg.critic))
    half = len(reward) // 2  # the first half's return-to-go is little truncated
    print(f"calibration episode: return {st.episode_return:.1f}, violations "
          f"{int(st.episode_cost)}; real reward per step mean {reward.mean():.4f} (range "
          f"{reward.min():.3f}-{reward.max():.3f}), the reward head's one-step mean "
          f"{pred.mean():.4f}, correlation {np.corrcoef(reward, pred)[0, 1]:.3f}; first half: "
          f"real discounted return-to-go mean {togo[:half].mean():.3f}, value critic "
          f"{v[:, :half].mean():.3f} (members {v[:, :half].mean(1).min():.3f}-"
          f"{v[:, :half].mean(1).max():.3f}), correlation "
          f"{np.corrcoef(togo[:half], v[:, :half].mean(0))[0, 1]:.3f}", flush=True)


def member_values(ag, states) -> str:
    cfg = ag.cfg
    v = np.asarray(ensemble_values(ag.params.safety, jnp.broadcast_to(
        states, (cfg.model.ensemble_size,) + states.shape), ag.params.stats, cfg.critic))
    return (f"safety members {' '.join(f'{x:.2f}' for x in v.mean(1))}, worst >= eps_safe on "
            f"{(v.max(0) >= ag.eps_safe).mean():.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--pairs", type=int, default=1500)
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--states", type=Path, default=None)
    a = ap.parse_args()
    tr = load(a.run, a.set)
    if a.calibrate:
        calibrate(tr)
        if not a.pairs:
            return
    ag, buf = tr.agent, tr.buffer
    print(f"{a.run}: episode {tr.episode}, lambda {float(ag.params.lagrange):.4f}; "
          f"return / violations / length per explored episode, no filter")
    states = None if a.states is None else jnp.asarray(
        np.array([r["obs"] for r in json.loads(a.states.read_text())]), jnp.float32)
    values = (lambda: "") if states is None else (lambda: "; " + member_values(ag, states))
    print(f"pairs 0: {explore(tr, a.episodes)}{values()}", flush=True)
    t0, done = time.perf_counter(), 0
    while done < a.pairs:
        info = ag.run_pairs(buf, CHUNK)  # raises TrainingDivergedError if not finite
        done += CHUNK
        if done % a.every == 0:
            print(f"pairs {done} ({time.perf_counter() - t0:.0f} s; lambda "
                  f"{float(ag.params.lagrange):.4f}, imagined reward return "
                  f"{float(info['reward_return']):.2f}, cost return "
                  f"{float(info['cost_return']):.2f}): {explore(tr, a.episodes)}{values()}",
                  flush=True)
    if a.calibrate:
        calibrate(tr)
    print(f"mean per pair: {np.nan if not done else (time.perf_counter() - t0) / done:.3f} s "
          "(the explored episodes included)")


if __name__ == "__main__":
    main()
