"""CASE at its defaults learns: on quad2d-stab and on an RWRL task (slow: opt-in, ``pytest -m
slow tests``; about 15 min of the 2 cores).

quad2d-stab, seed 1, 730 steps (``case-rl train --seed 1 --steps 730``): measured
(2026-12-16) return 30.0 in episode 1, 193.9 and 203.9 in episodes 4 and 5 (6.6x), and no
violation after the filter's warm-up (119 / 794 steps, all in episodes 1-3). Asserted: the
mean of the last 2 episodes > 3x episode 1, and no more violations after episode 3 than
the former model budget's 43 (tests/test_learning.py's ``filter`` run).

rwrl-cartpole (swing-up, slider constraint), seed 0, 4 000 env steps (four 1 000-step
episodes). From episode 2 on the policy trains on the model after every episode. What it
learns this early is to swing the pole by driving the cart into the slider limit (most
steps still violate: docs/notes/benchmark-tasks.md, the rwrl-cartpole sections), so the
test checks return against a uniform random policy's, not safety.

Measured on this machine kind (seed 0): the uniform random policy's mean return over 10
episodes (``case_rl.experiments.evaluate.random_policy``, starts 100-109) 25.1 (4.8-79.2);
CASE at the defaults (the model fitted per env step) returned 1.3, 55.8, 70.9 and 156.9
(episodes 2-4: mean 94.5, 3.8x random). Asserted: episodes 2-4 > 2.5x random.
"""

import csv

import pytest

from case_rl.agents.case import CASEConfig
from case_rl.experiments.evaluate import random_policy
from case_rl.training.trainer import Trainer

# minutes of training: opt-in (`pytest -m slow tests`), see pyproject.toml
pytestmark = pytest.mark.slow

STEPS = 4000
TASK = "rwrl-cartpole"


def test_case_return_rises_above_random_on_rwrl_cartpole(tmp_path):
    cfg = CASEConfig().with_overrides([f"train.task={TASK}", f"train.total_steps={STEPS}",
                                       "train.seed=0"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    with (tmp_path / "metrics.csv").open() as f:
        returns = [float(r["episode_return"]) for r in csv.DictReader(f)]
    assert len(returns) == 4, returns
    random_return = sum(st.episode_return for st in random_policy(TASK, 10)) / 10
    assert sum(returns[1:]) / 3 > 2.5 * random_return, (returns, random_return)


def test_case_at_its_defaults_learns_quad2d_stab(tmp_path):
    cfg = CASEConfig().with_overrides(["train.total_steps=730", "train.seed=1"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    with (tmp_path / "metrics.csv").open() as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    returns = [r["episode_return"] for r in rows]
    assert len(returns) >= 5, returns
    assert sum(returns[-2:]) / 2 > 3.0 * returns[0], returns  # measured 6.6x
    warm = cfg.filter.warmup_episodes
    assert sum(r["episode_cost"] for r in rows[warm:]) < 43, rows  # measured 0
