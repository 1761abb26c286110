"""CASE learns on an RWRL task: rwrl-cartpole (swing-up, slider constraint), defaults, seed 0.

A regression test sized to CI: 4 000 env steps (four 1 000-step episodes, ~2 min on the 2
cores alone). From episode 2 on the policy trains on the model after every episode. What it
learns this early is to swing the pole by driving the cart into the slider limit (most
steps still violate: docs/results.md, the rwrl-cartpole section), so the test checks return
against a uniform random policy's, not safety.

Measured on this machine kind (seed 0): the random policy's mean return over the test's 5
episodes 16.5 (5.7-35.7); CASE's episodes 2-4 returned 71.6, 69.0 and 59.7 (mean 66.8,
4.0x random) at the defaults, and 73.9, 118.7 and 38.7 (4.7x) with
``model.classifier_layers=2``. Asserted: > 2.5x.
"""

import csv

import numpy as np

from case_rl.agents.case import CASEConfig
from case_rl.envs import make
from case_rl.training.trainer import Trainer

STEPS = 4000
TASK = "rwrl-cartpole"


def _random_policy_return(episodes: int = 5) -> float:
    env, rng, total = make(TASK, seed=0), np.random.default_rng(0), 0.0
    for k in range(episodes):
        env.reset(seed=100 + k)
        done = False
        while not done:
            _, r, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            total, done = total + r, terminated or truncated
    return total / episodes


def test_case_return_rises_above_random_on_rwrl_cartpole(tmp_path):
    cfg = CASEConfig().with_overrides([f"train.task={TASK}", f"train.total_steps={STEPS}",
                                       "train.seed=0"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    with (tmp_path / "metrics.csv").open() as f:
        returns = [float(r["episode_return"]) for r in csv.DictReader(f)]
    assert len(returns) == 4, returns
    random_return = _random_policy_return()
    assert sum(returns[1:]) / 3 > 2.5 * random_return, (returns, random_return)
