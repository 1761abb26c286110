"""CASE learns at its defaults, and its filter lowers the violations (three runs side by
side on the 2 cores, ``case-rl train`` with no ``--set``).

``quad2d``: ``case-rl train --task quad2d-stab --seed 0 --steps 1000``. Measured
(docs/runs/pilots/quad2d-stab-case-evidence-s0.csv, the same settings): returns 13.9, 24.0,
75.1, 147.2, 176.0, 83.2 in episodes 1-6 (episodes 5-6: 9.3x episode 1). The filter is not
armed in these episodes: its trigger false-alarms on 38-100 % of the states that turned
out safe (filter.arming=evidence). Asserted: the mean of the last 2 episodes > 4x episode 1.

``hopper`` / ``hopper_nofilter``: ``case-rl train --task SafetyHopperVelocity-v1 --seed 0
--steps 1000``, with and without the filter. The filter counts a predicted fall
(``filter.terminal_value``, derived from the task: the hopper can fall). Measured on this
machine: both runs are identical until the filter first acts (episode 8, step 222); from
then on the filter run explored with 2 violations to step 1 789 (its episode 14 the full
1 000 steps, return 979) where the no-filter twin had 69 by step 1 046 (19 against 86 in
all, the 17 before the filter first acted; CSVs: the first 14 episodes of
docs/runs/pilots/SafetyHopperVelocity-v1-case-terminal-s0.csv, a longer run of the same
settings, and docs/runs/pilots/SafetyHopperVelocity-v1-case-nofilter-pilotg-s0.csv).
Asserted: the filter run's violations from the episode it first acted in < 0.5x the
twin's over the same episodes, and the twin has some (>= 20), so the comparison means
something.

**Why Hopper for the filter, not quad2d-stab**: on quad2d-stab the young safety critic
over-rates the policy's own safe states, so the evidence check keeps the filter off through
the first ~1 600 steps (docs/notes/defaults-across-tasks.md, section 25). On Hopper the
check passes after the warm-up and the filter acts within the budget the suite affords.

The runs are deterministic on one machine but not across CPUs (floating-point order), so
the thresholds keep a margin against the measured runs. CASE on rwrl-cartpole is the slow
check ``tests/test_learning_defaults.py``.
"""

import csv
import os
import subprocess
import sys

import pytest
from conftest import FAST_COMPILE

from case_rl.agents.case import CASEConfig

# the default XLA optimisation: the thresholds were measured with it (conftest.py)
LEARNING_ENV = {**os.environ,
                "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").replace(FAST_COMPILE, "").strip()}
HOPPER = ["--task", "SafetyHopperVelocity-v1", "--seed", "0", "--steps", "1000"]
RUNS = {"quad2d": ["--task", "quad2d-stab", "--seed", "0", "--steps", "1000"],
        "hopper": HOPPER,
        "hopper_nofilter": HOPPER + ["--set", "filter.enabled=false"]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    procs = {}
    for name, args in RUNS.items():
        cmd = [sys.executable, "-m", "case_rl.cli", "train", "--quiet", "--out",
               str(root / name), *args]
        procs[name] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       text=True, env=LEARNING_ENV)
    out = {}
    for name, proc in procs.items():
        log, _ = proc.communicate(timeout=2400)
        assert proc.returncode == 0, log[-3000:]
        with (root / name / "metrics.csv").open() as f:
            out[name] = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    return out


def test_case_return_improves_over_the_first_episode(runs):
    returns = [r["episode_return"] for r in runs["quad2d"]]
    assert len(returns) >= 5, returns
    # measured 9.3x (module docstring)
    assert sum(returns[-2:]) / 2 > 4.0 * returns[0], returns


def _first_filtered(rows) -> int:
    first = next((i for i, r in enumerate(rows) if r["filter_rate"] > 0), None)
    assert first is not None, f"the filter never acted: {rows}"
    return first


def test_filter_lowers_violations_versus_no_filter(runs):
    with_filter, without = runs["hopper"], runs["hopper_nofilter"]
    start = _first_filtered(with_filter)
    # the runs are the same until the filter first acts
    for a, b in zip(with_filter[:start], without[:start]):
        assert (a["episode_return"], a["episode_cost"]) == (b["episode_return"], b["episode_cost"])
    # from the episode the filter first acted in to the same budget (both runs end at the
    # first episode end at or after 1 000 steps)
    after = lambda rows: sum(r["episode_cost"] for r in rows[start:])  # noqa: E731
    assert after(without) >= 20, without  # measured 69: there were violations to prevent
    assert after(with_filter) < 0.5 * after(without), (after(with_filter), after(without))


def test_filter_acts_only_after_its_warm_up(runs):
    rows = runs["hopper"]
    warm = CASEConfig().filter.warmup_episodes
    assert all(r["filter_rate"] == 0.0 for r in rows[:warm])
    assert max(r["filter_rate"] for r in rows[warm:]) > 0.0
    assert all(r["filter_rate"] == 0.0 for r in runs["hopper_nofilter"])
    assert all(r["lagrange_multiplier"] >= 0.0 for r in rows)
    # and only in an episode that its evidence check armed it for (filter.arming=evidence)
    for run in (rows, runs["quad2d"]):
        for before, row in zip(run, run[1:]):
            assert row["filter_rate"] == 0.0 or before["filter_armed"] == 1.0, (before, row)
