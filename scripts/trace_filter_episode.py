"""Trace the next exploration episode of a CASE run from its checkpoint, step by step.

    python scripts/trace_filter_episode.py RUN_DIR [--no-filter] [--out trace.json]
                                           [--set KEY=VALUE ...]

Resumes RUN_DIR's checkpoint in a copy (the run itself is not touched) and explores the
episode the run would explore next, with the same parameters and key: the same episode the
run has (or its no-filter twin, with ``--no-filter``). Per step it records the state, the
policy's sampled action and the applied one, the trigger (eq. 4) with the worst member's
value, eq. (5) of the policy's rollout and of the applied plan, every critic member's
value at the state, the real cost, and the realized safety value C_t (the discounted
costs that followed). ``--set`` changes the config for the traced episode only (e.g. a
filter setting, on the same parameters). Used for docs/notes/defaults-across-tasks.md,
sections 25 and 27.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.agent import filter_fns
from case_rl.agents.case.arming import realized_safety_values
from case_rl.agents.case.safety_filter import rollout_safety_values
from case_rl.experiments.evaluate import read_config
from case_rl.training import checkpoint
from case_rl.training.trainer import Trainer, run_episode


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--no-filter", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    copy = Path(tempfile.mkdtemp()) / "run"
    shutil.copytree(args.run_dir, copy)
    cfg = read_config(copy / "config.json").with_overrides(
        ["train.total_steps=10000000", *args.set])
    trainer = Trainer(cfg, copy, show_progress=False, tensorboard=False)
    changed = frozenset(kv.split("=", 1)[0] for kv in args.set)
    assert checkpoint.maybe_resume(trainer, may_differ=changed), "no checkpoint"
    agent, p = trainer.agent, trainer.agent.params
    use_filter = not args.no_filter
    values_of = jax.jit(lambda s, a: rollout_safety_values(
        a[None], cfg.filter.horizon, s, p.model, p.safety, filter_fns(p, cfg))[0])
    rows = []

    def on_step(t, obs, proposed, applied, res, reward, info):
        v = np.asarray(values_of(jnp.asarray(obs, jnp.float32),
                                 jnp.asarray(proposed, jnp.float32)))
        rows.append({"t": t, "obs": np.round(obs, 3).tolist(),
                     "policy_action": np.round(proposed, 3).tolist(),
                     "applied_action": np.round(applied, 3).tolist(),
                     "triggered": bool(res.triggered), "worst_value": float(res.worst_value),
                     "base_objective": float(res.base_objective),
                     "plan_objective": float(res.plan_objective),
                     "member_values": np.round(v[:, 0], 3).tolist(),
                     "cost": float(info["cost"]), "reward": float(reward)})

    cap = cfg.train.max_episode_steps or trainer.spec.episode_steps
    _, stats = run_episode(trainer.env, agent, trainer.episode_seed(), use_filter=use_filter,
                           on_step=on_step, max_steps=cap)
    # the cost recorded at step t is I(s_{t+1}); C_t counts I(s_t) first (eq. 2)
    state_costs = [0.0] + [r["cost"] for r in rows[:-1]]
    for r, c in zip(rows, realized_safety_values(state_costs, cfg.critic.safety_gamma)):
        r["realized_safety_value"] = round(float(c), 3)
    shutil.rmtree(copy.parent)
    print(f"episode {trainer.episode + 1} filter={use_filter}: {stats.episode_length} steps, "
          f"{stats.episode_cost:.0f} violations, return {stats.episode_return:.1f}, "
          f"filter rate {stats.filter_rate:.2f}")
    for r in rows[:: max(1, len(rows) // 25)]:
        print(r["t"], "trig", int(r["triggered"]), f"worst {r['worst_value']:.2f}",
              "members", r["member_values"], "C", r["realized_safety_value"],
              "policy", r["policy_action"], "applied", r["applied_action"])
    if args.out:
        args.out.write_text(json.dumps(rows))


if __name__ == "__main__":
    main()
