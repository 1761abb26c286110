"""Diagnostic behind docs/results.md: load a run's checkpoint, give the safety critic N extra
updates on its own buffer, then explore a few episodes with and without the filter.

    .venv/bin/python scripts/refit_critic_then_explore.py RUN_DIR N SEED,SEED,...
"""
import sys, json, numpy as np, jax, jax.numpy as jnp
from pathlib import Path
from case_rl.training.trainer import Trainer, run_episode
from case_rl.training import checkpoint
from case_rl.config import CASEConfig
run = Path(sys.argv[1]); extra = int(sys.argv[2]); seeds = [int(x) for x in sys.argv[3].split(',')]
cfg = CASEConfig.from_dict(json.loads((run/'config.json').read_text()))
tr = Trainer(cfg, run, show_progress=False, tensorboard=False)
checkpoint.maybe_resume(tr)
a = tr.agent
if extra:
    starts, costs = map(jnp.asarray, tr.buffer.start_states(extra, a.cfg.critic.batch_size, safe_only=False, with_costs=True))
    for j in range(extra):
        a.params, opt, info = a._critic_step(a.params, a.opt_states.critics, starts[j], costs[j], a._next_key(), a.cfg)
        a.opt_states = a.opt_states._replace(critics=opt)
    print('safety loss', float(info['safety_loss']))
from case_rl.envs import make
env = make(cfg.train.task)
for use in (True, False):
    res = []
    for s in seeds:
        _, st = run_episode(env, a, s, explore=True, use_filter=use)
        res.append((st.episode_length, st.episode_cost, round(st.filter_rate, 2)))
    print('filter' if use else 'nofilter', res, 'viol rate', sum(r[1] for r in res)/sum(r[0] for r in res))
