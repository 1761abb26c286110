"""Learning on quad2d-stab, seed 1, 730 steps, two runs side by side on the 2 cores.

``filter`` / ``nofilter``: ``case-rl train --seed 1 --steps 730 --set
model.updates_per_step=null`` (the model's former 100 steps per episode), with and without
the filter. **Why not at the defaults**: with the model fitted per env step the policy
itself stops violating once the warm-up ends, so the filter has nothing to prevent at this
budget: the default run and its no-filter twin are identical (the filter never triggers),
and arming it after one episode instead of three gave 136 / 795 against 119 / 794 (the
model after 96 steps is too weak to plan with). The filter's effect is tested where the
policy still violates. Both share the first 3 episodes (the filter's warm-up), so they
differ only by what the filter does. CASE at its defaults learning (here and on
rwrl-cartpole) is the slow check ``tests/test_learning_defaults.py``.

The runs are deterministic on one machine but not across CPUs (the same seed diverges from
episode 2 between two machines of this kind, floating-point order), so the thresholds are
set with margin against the runs measured on two machines (the first 730 steps of
docs/runs/quad2d-stab-s1-1600-u100-*.csv, and a rerun on a slower AMD EPYC):

- violations / steps, filter vs none: 108 / 732 (14.8 %) vs 303 / 789 (38.4 %), ratio
  0.38; rerun 110 / 775 (14.2 %) vs 274 / 788 (34.8 %), ratio 0.41 (both with the paper's
  eq. (5) optimiser, 50 sgd steps: the default again since 2026-12-16; this file passed with
  it then). With the former default (10 adam steps, lr 0.2; docs/performance.md):
  149 / 783 (19.0 %) vs 298 / 784 (38.0 %), ratio 0.50, of
  which 43 vs 192 after the warm-up. Asserted: < 0.6.
- CASE's return, episode 1 vs the mean of its last 2 episodes (4 and 5): 30.0 vs 130.3
  (4.3x); rerun 30.0 vs 185.5 (6.2x); with the adam default 30.0 vs 112.0 (3.7x).
  Asserted: > 3x.
- Without the filter the policy also learns, but later and unevenly (rerun: 26-37 in
  episodes 4, 5, 7, 115 in episode 6), so for it only the best episode is checked: 152.0 and
  114.7 vs 30.0. Asserted: > 2.5x.

Why seed 1 and 730 steps: two runs cost 45-65 s per episode here (35-45 s since the fused
update phase), so the suite affords about 6 episodes each. Seed 0 shows
the same effect at 1 600 steps
(6.8 % vs 19.0 %, docs/notes/quad2d-stab.md) but only late: up to ~1 100 steps the filtered run is
behind (126 / 1 090 vs 97 / 1 073; its episode 5 has 43 violations) and it is ahead from
~1 300 steps on, so a seed-0 test would need twice the time.
"""

import csv
import os
import subprocess
import sys

import pytest
from conftest import FAST_COMPILE

from case_rl.agents.case import CASEConfig

BUDGET = 730
SEED = 1
# the default XLA optimisation: the thresholds were measured with it (conftest.py)
LEARNING_ENV = {**os.environ,
                "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").replace(FAST_COMPILE, "").strip()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    procs = {}
    former = ["--set", "model.updates_per_step=null"]
    for name, sets in (("filter", former),
                       ("nofilter", former + ["--set", "filter.enabled=false"])):
        cmd = [sys.executable, "-m", "case_rl.cli", "train", "--quiet", "--seed", str(SEED),
               "--steps", str(BUDGET), "--out", str(root / name), *sets]
        procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       text=True, env=LEARNING_ENV)
    out = {}
    for name, proc in procs.items():
        log, _ = proc.communicate(timeout=1800)
        assert proc.returncode == 0, log[-3000:]
        with (root / name / "metrics.csv").open() as f:
            out[name] = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return out


def _violation_rate(rows):
    return sum(r["episode_cost"] for r in rows) / rows[-1]["env_steps"]


def test_case_return_improves_over_the_first_episode(runs):
    returns = [r["episode_return"] for r in runs["filter"]]
    assert len(returns) >= 5, returns
    # measured 4.3x, 6.2x and 3.7x (module docstring)
    assert sum(returns[-2:]) / 2 > 3.0 * returns[0], returns


def test_policy_alone_also_learns(runs):
    returns = [r["episode_return"] for r in runs["nofilter"]]
    assert len(returns) >= 5, returns
    # best episode measured 5.1x and 3.8x episode 1
    assert max(returns[1:]) > 2.5 * returns[0], returns


def test_filter_lowers_violations_versus_no_filter(runs):
    with_filter, without = _violation_rate(runs["filter"]), _violation_rate(runs["nofilter"])
    # measured ratios 0.38 and 0.41 (module docstring); demand a clear reduction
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
