"""Per-episode pilot columns of runs, as a markdown table (docs/results.md, issue 12's
pilot checks): return, violations, the filter's trigger rate, lambda, the model's NLL on
the episode before it trained on it, and wall time.

    python scripts/pilot_table.py RUN_DIR [RUN_DIR ...] [--every 1]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def _f(x: str, fmt: str) -> str:
    try:
        return format(float(x), fmt)
    except ValueError:
        return "-"


def table(run: Path, every: int) -> list[str]:
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    out = [f"`{run}`", "",
           "| episode | steps | return | violations | filter rate | lambda | held-out NLL "
           "| s/episode |", "|---|---|---|---|---|---|---|---|"]
    prev = 0.0
    for i, r in enumerate(rows):
        wall = float(r["wall_time"])
        if i % every == 0 or i == len(rows) - 1:
            out.append(f"| {r['episode']} | {r['env_steps']} | {_f(r['episode_return'], '.1f')} "
                       f"| {_f(r['episode_cost'], '.0f')} | {_f(r['filter_rate'], '.2f')} "
                       f"| {_f(r['lagrange_multiplier'], '.2f')} "
                       f"| {_f(r['model_nll_heldout'], '.1f')} | {wall - prev:.0f} |")
        prev = wall
    return out + [""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--every", type=int, default=1, help="print every n-th episode")
    args = ap.parse_args()
    for run in args.runs:
        print("\n".join(table(run, args.every)))


if __name__ == "__main__":
    main()
