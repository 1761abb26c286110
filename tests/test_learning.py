"""Learning on quad2d-stab with the default config (the paper's networks), seed 1.

``case-rl train --seed 1 --steps 1000`` with the filter and with
``--set filter.enabled=false``, the two side by side on the 2 cores. Both share the first 3
episodes (the filter's warm-up), so they differ only by what the filter does.

Thresholds are the same runs' numbers measured on this machine (the first 1 000 steps of
docs/runs/quad2d-stab-s1-1600-u100-*.csv), with a margin: episode-1 return 30.0, mean of
the last 3 episodes 171.4 with the filter and 122.0 without; violations / steps
108 / 1 232 (8.8 %) with the filter and 303 / 1 039 (29.2 %) without (ratio 0.30).

Why seed 1 and 1 000 steps: two default-config runs cost about 45 s per episode here, so
the suite affords about 7 episodes each. Seed 0 shows the same effect at 1 600 steps
(6.8 % vs 19.0 %, docs/results.md) but only late: up to ~1 100 steps the filtered run is
behind (126 / 1 090 vs 97 / 1 073; its episode 5 has 43 violations) and it is ahead from
~1 300 steps on, so a seed-0 test would need twice the time.
"""

import csv
import subprocess
import sys

import pytest

from case_rl.config import CASEConfig

BUDGET = 1000
SEED = 1


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    procs = {}
    for name, sets in (("filter", []), ("nofilter", ["--set", "filter.enabled=false"])):
        cmd = [sys.executable, "-m", "case_rl.cli", "train", "--quiet", "--seed", str(SEED),
               "--steps", str(BUDGET), "--out", str(root / name), *sets]
        procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       text=True)
    out = {}
    for name, proc in procs.items():
        log, _ = proc.communicate(timeout=1800)
        assert proc.returncode == 0, log[-3000:]
        with (root / name / "metrics.csv").open() as f:
            out[name] = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return out


def _violation_rate(rows):
    return sum(r["episode_cost"] for r in rows) / rows[-1]["env_steps"]


@pytest.mark.parametrize("name", ["filter", "nofilter"])
def test_return_improves_over_the_first_episode(runs, name):
    returns = [r["episode_return"] for r in runs[name]]
    assert len(returns) >= 6, returns
    # measured 171.4 (filter) and 122.0 (no filter) vs 30.0 in episode 1
    assert sum(returns[-3:]) / 3 > 3.0 * returns[0], returns


def test_filter_lowers_violations_versus_no_filter(runs):
    with_filter, without = _violation_rate(runs["filter"]), _violation_rate(runs["nofilter"])
    # measured 0.088 vs 0.292 (ratio 0.30); demand a clear reduction, not just any
    assert with_filter < 0.6 * without, (with_filter, without)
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
