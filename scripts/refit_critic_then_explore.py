"""Diagnostic behind docs/results.md: is the filter limited by an under-trained safety critic?

Loads a run's checkpoint (parameters + replay buffer), gives the critics N extra updates
on that buffer, then explores a few episodes with and without the filter from the same
initial states and prints their lengths, violations and trigger rates.

    .venv/bin/python scripts/refit_critic_then_explore.py RUN_DIR N SEED[,SEED...]
"""

import json
import sys
from pathlib import Path

import jax.numpy as jnp

from case_rl.agents.case import CASEConfig
from case_rl.envs import make
from case_rl.training import checkpoint
from case_rl.training.trainer import Trainer, run_episode


def main(run_dir: str, extra: int, seeds: list[int]) -> None:
    run = Path(run_dir)
    cfg = CASEConfig.from_dict(json.loads((run / "config.json").read_text()))
    trainer = Trainer(cfg, run, show_progress=False, tensorboard=False)
    checkpoint.maybe_resume(trainer)
    agent = trainer.agent
    if extra:
        starts, costs = map(jnp.asarray, trainer.buffer.start_states(
            extra, cfg.critic.batch_size, safe_only=False, with_costs=True))
        for j in range(extra):
            agent.params, opt, info = agent._critic_step(
                agent.params, agent.opt_states.critics, starts[j], costs[j],
                agent._next_key(), cfg, agent.cost_fn)
            agent.opt_states = agent.opt_states._replace(critics=opt)
        print(f"after {extra} extra critic updates: safety loss {float(info['safety_loss']):.3f}")
    env = make(cfg.train.task)
    for use_filter in (True, False):
        stats = [run_episode(env, agent, s, explore=True, use_filter=use_filter)[1]
                 for s in seeds]
        steps = sum(s.episode_length for s in stats)
        cost = sum(s.episode_cost for s in stats)
        print(f"{'filter' if use_filter else 'no filter':>9}: "
              f"{[(s.episode_length, s.episode_cost, round(s.filter_rate, 2)) for s in stats]}"
              f"  violation rate {cost / steps:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), [int(x) for x in sys.argv[3].split(",")])
