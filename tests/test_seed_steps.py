"""``train.random_steps``: the first episodes act uniformly over the action box (seed data
for the model), whole episodes, then pi_theta takes over."""

import numpy as np
import pytest
from conftest import TINY

from case_rl.agents.case.config import CASEConfig
from case_rl.algos import ALGORITHMS, default_config
from case_rl.config import ConfigError
from case_rl.training.trainer import Trainer


def test_seed_episodes_span_the_action_box_then_the_policy_acts(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=240", "train.random_steps=60"])
    tr = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    tr.train()
    buf = tr.buffer
    act, ep = buf.view("act"), buf.episode[:buf.size]
    starts = {e: int(np.argmax(ep == e)) for e in np.unique(ep)}  # first row of each episode
    seeded = [e for e, row in starts.items() if row < 60]
    later = [e for e, row in starts.items() if row >= 60]
    assert seeded and later, (starts, "the run must have episodes on both sides of 60 steps")
    for e in seeded:  # uniform on [-1, 1]: mean |a| 0.5 (whole episodes, also past step 60)
        a = np.abs(act[ep == e])
        assert a.mean() > 0.35 and a.max() > 0.8, (e, a.mean(), a.max())
    # the young tanh-Gaussian policy (std ~0.14 at initialisation) acts near its mean
    young = np.abs(act[np.isin(ep, later)])
    assert young.mean() < 0.3, young.mean()


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_algorithm_takes_seed_episodes_and_refuses_a_negative_count(algo):
    # the shared trainer acts the seed episodes, so every algorithm's config has the key
    assert default_config(algo).with_overrides(["train.random_steps=60"]).validate(
        ).train.random_steps == 60
    with pytest.raises(ConfigError, match="train.random_steps must be >= 0"):
        default_config(algo).with_overrides(["train.random_steps=-1"]).validate()


def test_seed_actions_keep_to_their_range_and_a_bad_range_is_refused(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=120", "train.random_steps=60",
                                              "train.random_action_range=0.25"])
    tr = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    tr.train()
    act, ep = tr.buffer.view("act"), tr.buffer.episode[:tr.buffer.size]
    seeded = np.abs(act[ep == ep[0]])
    # uniform on [-0.25, 0.25]: within it, and spread over it (mean |a| 0.125)
    assert seeded.max() <= 0.25 and seeded.max() > 0.2, seeded.max()
    assert 0.09 < seeded.mean() < 0.16, seeded.mean()
    for bad in ("0", "1.5", "-0.5"):
        with pytest.raises(ConfigError, match=r"train.random_action_range must lie in \(0, 1\]"):
            CASEConfig().with_overrides([f"train.random_action_range={bad}"]).validate()
