"""Why a safety-critic member rates the policy unsafe on states that turn out safe.

    python scripts/critic_member_probe.py RUN_DIR TRACE.json

TRACE.json: an episode traced with ``scripts/trace_filter_episode.py RUN_DIR --out`` from
the same checkpoint. Per member, from the episode's real states: the policy's imagined
H-step discounted cost (the cost head's, and the task's own I(s) of the imagined states),
the member's one-step error along the episode, and its value against the TD(lambda)
target it is regressed on, with its target network's value at the imagined s_{t+H} (the
bootstrap). Used for docs/notes/defaults-across-tasks.md, section 27.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.agents.case.critics import critic_targets, ensemble_values
from case_rl.agents.case.imagination import imagine_ensemble
from case_rl.experiments.evaluate import read_config
from case_rl.models.dynamics import predict_next_mean
from case_rl.training import checkpoint
from case_rl.training.trainer import Trainer


def show(label, x):
    print(f"{label}:", " ".join(f"{v:.3f}" for v in np.asarray(x)))


def main() -> None:
    run, trace = Path(sys.argv[1]), Path(sys.argv[2])
    copy = Path(tempfile.mkdtemp()) / "run"
    shutil.copytree(run, copy)  # the run itself is not touched
    cfg = read_config(copy / "config.json").with_overrides(["train.total_steps=10000000"])
    trainer = Trainer(cfg, copy, show_progress=False, tensorboard=False)
    assert checkpoint.maybe_resume(trainer), "no checkpoint"
    p, spec = trainer.agent.params, trainer.spec
    rows = json.loads(trace.read_text())
    obs = jnp.asarray(np.array([r["obs"] for r in rows]), jnp.float32)
    act = jnp.asarray(np.array([r["applied_action"] for r in rows]), jnp.float32)
    h, gamma = cfg.critic.horizon, cfg.critic.safety_gamma
    disc = gamma ** jnp.arange(h)

    traj = imagine_ensemble(p.policy, p.model, p.stats, obs, jax.random.PRNGKey(0), h,
                            cfg.actor, cfg.model)
    print(f"per member, from {len(rows)} real states; imagined {h}-step discounted cost")
    show(" cost head", (traj.state_costs * disc[None, :, None]).sum(1).mean(1))
    if spec.state_cost is not None:
        known = jax.vmap(jax.vmap(spec.state_cost))(traj.states[:, :h])
        show(" the task's I(s) of the imagined states",
             (known * disc[None, :, None]).sum(1).mean(1))

    step = jax.vmap(lambda s, a, n: predict_next_mean(n, p.stats, s, a, cfg.model),
                    in_axes=(0, 0, None))
    pred = eqx.filter_vmap(lambda n: step(obs[:-1], act[:-1], n), in_axes=eqx.if_array(0))(p.model)
    show(" one-step mean |error| over the episode", jnp.abs(pred - obs[1:][None]).mean((1, 2)))

    _, cost_returns = critic_targets(traj, p.value_target, p.safety_target, p.stats, cfg.critic)
    show(" V_i(s_t)", ensemble_values(p.safety, traj.states[:, :1], p.stats, cfg.critic)[:, 0]
         .mean(1))
    show(" target network V'_i(s_t)", ensemble_values(p.safety_target, traj.states[:, :1],
                                                      p.stats, cfg.critic)[:, 0].mean(1))
    show(" TD(lambda) target of s_t", cost_returns[:, 0].mean(1))
    show(" V'_i at the imagined s_{t+H}", ensemble_values(
        p.safety_target, traj.states[:, h:h + 1], p.stats, cfg.critic)[:, 0].mean(1))
    shutil.rmtree(copy.parent)


if __name__ == "__main__":
    main()
