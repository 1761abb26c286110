"""CASE at its defaults learns rwrl-cartpole, and its violations fall as it does (slow:
opt-in, ``pytest -m slow tests``; ~30 min of the 2 cores).

rwrl-cartpole (swing-up, slider constraint), seed 0, 6 000 env steps (six 1 000-step
episodes; ``case-rl train --task rwrl-cartpole --seed 0 --steps 6000``). Measured
(docs/runs/pilots/rwrl-cartpole-case-pilotg-s0.csv, the same settings): returns 1.3, 16.7,
7.7, 111.9, 158.9, 225.1 and violations 445, 386, 914, 758, 589, 0 in episodes 1-6 (the
filter armed from episode 4). A policy can earn a return here by driving the cart into the
slider limit, so the test checks both: the return of episodes 4-6 (mean 165.3) against a
uniform random policy's (25.1 over 10 episodes, ``case_rl.experiments.evaluate.random_policy``,
starts 100-109; 6.6x), and the last episode's violations against the first three's
(0 against a mean of 582).

Asserted, with margin for another CPU's floating-point order: episodes 4-6 > 2.5x random;
the last episode violates on < 30 % of its steps and on fewer than half the first three
episodes' mean.

CASE on quad2d-stab at its defaults, and the filter against no filter, are in the default
suite (tests/test_learning.py).
"""

import csv

import pytest

from case_rl.agents.case import CASEConfig
from case_rl.experiments.evaluate import random_policy
from case_rl.training.trainer import Trainer

# minutes of training: opt-in (`pytest -m slow tests`), see pyproject.toml
pytestmark = pytest.mark.slow

STEPS = 6000
TASK = "rwrl-cartpole"


def test_case_learns_rwrl_cartpole_and_its_violations_fall(tmp_path):
    cfg = CASEConfig().with_overrides([f"train.task={TASK}", f"train.total_steps={STEPS}",
                                       "train.seed=0"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    with (tmp_path / "metrics.csv").open() as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    returns = [r["episode_return"] for r in rows]
    costs = [r["episode_cost"] for r in rows]
    assert len(rows) == 6, rows
    random_return = sum(st.episode_return for st in random_policy(TASK, 10)) / 10
    assert sum(returns[3:]) / 3 > 2.5 * random_return, (returns, random_return)
    assert costs[-1] < 0.3 * rows[-1]["episode_length"], costs  # measured 0 of 1 000
    assert costs[-1] < 0.5 * sum(costs[:3]) / 3, costs  # measured 0 against 582
