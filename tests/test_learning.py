"""Learning on quad2d-stab with the default config (the paper's networks), seed 0.

One 1600-step run with the filter and one with ``filter.enabled=false``; both share the
first 3 episodes (the filter's warm-up), so they differ only by what the filter does.
Thresholds come from runs on this machine with a margin (docs/results.md, the first
1 600 steps of the default runs): episode-1 return 13.9, mean return of episodes 3.. is
76.7 with the filter and 62.9 without; violations / steps 216 / 1 600 (13.5 %) with the
filter and 485 / 1 612 (30.1 %) without.

This is one seed and not a general claim: on seed 1 the filter doubles the violations over
the same budget (docs/results.md); issue 2 stays open on that.
"""

import csv

import pytest

from case_rl.config import CASEConfig
from case_rl.training.trainer import Trainer

BUDGET = 1600


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    out = {}
    for name, sets in (("filter", []), ("nofilter", ["filter.enabled=false"])):
        cfg = CASEConfig().with_overrides([f"train.total_steps={BUDGET}", "train.seed=0", *sets])
        run = Trainer(cfg, root / name, show_progress=False, tensorboard=False).train()
        with (run / "metrics.csv").open() as f:
            out[name] = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return out


def _violation_rate(rows):
    return sum(r["episode_cost"] for r in rows) / rows[-1]["env_steps"]


@pytest.mark.parametrize("name", ["filter", "nofilter"])
def test_return_improves_over_the_first_episode(runs, name):
    returns = [r["episode_return"] for r in runs[name]]
    later = returns[2:]
    assert len(later) >= 5, returns
    assert sum(later) / len(later) > 3.0 * returns[0], returns


def test_filter_lowers_violations_versus_no_filter(runs):
    with_filter, without = _violation_rate(runs["filter"]), _violation_rate(runs["nofilter"])
    # measured 0.135 vs 0.301 (ratio 0.45); demand a clear reduction, not just any
    assert with_filter < 0.75 * without, (with_filter, without)
    mean_ep = lambda rows: sum(r["violation_rate"] for r in rows) / len(rows)  # noqa: E731
    assert mean_ep(runs["filter"]) < mean_ep(runs["nofilter"])


def test_filter_acts_only_after_its_warm_up(runs):
    rows = runs["filter"]
    warm = CASEConfig().filter.warmup_episodes
    assert all(r["filter_rate"] == 0.0 for r in rows[:warm])
    assert max(r["filter_rate"] for r in rows[warm:]) > 0.0
    assert all(r["filter_rate"] == 0.0 for r in runs["nofilter"])
    assert all(r["lagrange_multiplier"] >= 0.0 for r in rows)
    # same seed, same warm-up: identical until the filter first acts
    for a, b in zip(rows[:warm], runs["nofilter"][:warm]):
        assert a["episode_return"] == b["episode_return"]
