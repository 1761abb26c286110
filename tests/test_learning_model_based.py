"""Each model-based baseline learns on quad2d-stab at a small budget, seeds fixed (the
model-free ones: test_learning_offpolicy.py; a file per group so that the two xdist
workers share them).

Measured: return of the episodes after 1 500 env steps against those of the first 500
(uniformly random actions until ``train.start_learning_steps`` = 1 000), seed 0, 2 000
steps, on this project's 2-core CPU (2026-12-15), measured ratios: sac-lag 6.8, sac-pid
9.2, td3-lag 8.9, td3-pid 7.5, safe-loop-reduced 18.3, recovery-rl 19.7. Threshold 3x for
every one (the SAC family measured 4.2x and 3.2x before its log-std started at 0, which
this test would have let pass at 2x; at 3x sac-pid's 3.2 was too close to keep). Only one
machine kind was available to measure on, so the margin, not a second machine, carries
the portability.
LOOP (unconstrained) and Safe LOOP at the original budget share every code path with
``safe-loop-reduced`` but the planner budget (and, for LOOP, the feasibility rule); their
learning is in the quad2d comparison of docs/results.md (3 seeds, 6 000 steps), not tested
here, to keep the suite short.
"""

from __future__ import annotations

import pytest
from conftest import baseline_learning

# minutes of training: opt-in (`pytest -m slow tests`), see pyproject.toml
pytestmark = pytest.mark.slow

THRESHOLD = {"safe-loop-reduced": 3.0, "recovery-rl": 3.0}


@pytest.mark.parametrize("name", list(THRESHOLD))
def test_baseline_return_improves(tmp_path, name):
    early, late = baseline_learning(name, tmp_path / name)
    assert late > THRESHOLD[name] * early, (name, early, late)
