"""Learning on quad2d-stab with the paper's networks, fixed seeds, a budget of minutes.

Thresholds come from runs on this machine (docs/results.md), with a margin: seed 0 gives
episode returns 13.9, 19.0, 217.1 without the filter, and 13.9 at the first episode vs a
mean of 66 over episodes 8-10 with it.
"""

import csv

import pytest

from case_rl.config import CASEConfig
from case_rl.training.trainer import Trainer


def _train(tmp_path, name, steps, overrides):
    cfg = CASEConfig().with_overrides([f"train.total_steps={steps}", "train.seed=0"] + overrides)
    out = Trainer(cfg, tmp_path / name, show_progress=False, tensorboard=False).train()
    with (out / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def test_cmbac_improves_return_within_three_episodes(tmp_path):
    rows = _train(tmp_path, "nofilter", 400, ["filter.enabled=false"])
    returns = [r["episode_return"] for r in rows]
    assert len(returns) >= 3
    assert sum(returns[1:3]) / 2 > 3.0 * returns[0], returns
    assert all(r["filter_rate"] == 0.0 for r in rows)


def test_case_with_filter_improves_return(tmp_path):
    rows = _train(tmp_path, "filter", 950, [])
    returns = [r["episode_return"] for r in rows]
    assert sum(returns[-3:]) / 3 > 2.0 * returns[0], returns
    # the filter is off for its warm-up episodes, then it acts
    assert rows[0]["filter_rate"] == 0.0
    assert max(r["filter_rate"] for r in rows[2:]) > 0.0
    assert all(r["lagrange_multiplier"] >= 0.0 for r in rows)
