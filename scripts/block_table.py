"""Runs summarised in blocks of episodes, as a markdown table (the 50 000-step tables of
docs/results.md): mean return, violations and mean filter rate per block, the mean of the
last 5 episodes, the best episode and lambda at the end.

    python scripts/block_table.py RUN_DIR [RUN_DIR ...] [--blocks 5] [--steps N]

A run directory (``metrics.csv`` inside) or a metrics CSV itself (``docs/runs/...csv``).
Each run is cut into ``--blocks`` equal runs of episodes (the last block takes the rest),
or with ``--steps N`` into blocks of N env steps (an episode belongs to the block its last
step falls in): for early-terminating tasks, whose episodes vary in length, with the
episodes, mean episode length and violation rate per block too.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def load(path: str) -> list[dict]:
    p = Path(path)
    with (p / "metrics.csv" if p.is_dir() else p).open() as f:
        return list(csv.DictReader(f))


def blocks(rows: list[dict], n: int) -> list[list[dict]]:
    if not rows:
        raise SystemExit("a run without episodes")
    size = max(1, len(rows) // n)
    cuts = [rows[i * size:(i + 1) * size] for i in range(n - 1)] + [rows[(n - 1) * size:]]
    return [b for b in cuts if b]


def _mean(rows, key):
    if any(r.get(key) in (None, "") for r in rows):  # e.g. a baseline's CSV: no filter_rate
        return float("nan")
    return sum(float(r[key]) for r in rows) / len(rows)


def row(name: str, rows: list[dict], n: int) -> str:
    bs = blocks(rows, n)
    ret = " / ".join(f"{_mean(b, 'episode_return'):.0f}" for b in bs)
    viol = " / ".join(f"{sum(float(r['episode_cost']) for r in b):.0f}" for b in bs)
    filt = " / ".join(f"{_mean(b, 'filter_rate'):.2f}" for b in bs)
    last5 = _mean(rows[-5:], "episode_return")
    best = max(float(r["episode_return"]) for r in rows)
    lam = float(rows[-1]["lagrange_multiplier"])
    return f"| {name} | {ret} | {viol} | {filt} | {last5:.0f} / {best:.0f} | {lam:.2f} |"


def step_blocks(rows: list[dict], size: int) -> list[list[dict]]:
    if not rows:
        raise SystemExit("a run without episodes")
    out: dict[int, list[dict]] = {}
    # a run's last episode may end a few steps past its budget: it stays in the last block
    last = max(0, (int(rows[-1]["env_steps"]) // size) * size - 1) // size
    for r in rows:
        out.setdefault(min((int(r["env_steps"]) - 1) // size, last), []).append(r)
    return [out[k] for k in sorted(out)]


def step_row(name: str, rows: list[dict], size: int) -> str:
    cells = []
    for b in step_blocks(rows, size):
        steps = sum(int(r["episode_length"]) for r in b)
        viol = sum(float(r["episode_cost"]) for r in b)
        filt = _mean(b, "filter_rate")
        cells.append(f"{len(b)} ep, {steps / len(b):.0f} steps, {_mean(b, 'episode_return'):.0f}"
                     f", {viol:.0f} ({100 * viol / steps:.0f} %)"
                     + ("" if filt != filt else f", {filt:.2f}"))
    lam = float(rows[-1]["lagrange_multiplier"])
    return f"| {name} | {' / '.join(cells)} | {lam:.2f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, metavar="N",
                    help="blocks of N env steps instead of --blocks episode blocks")
    args = ap.parse_args()
    if args.steps is not None:
        print(f"| run | per block of {args.steps} steps: episodes, mean length, mean return, "
              "violations (rate), filter rate | lambda at the end |")
        print("|---|---|---|")
        for path in args.runs:
            print(step_row(path, load(path), args.steps))
        return
    print("| run | mean return per block | violations per block | filter rate per block "
          "| last 5 / best episode | lambda at the end |")
    print("|---|---|---|---|---|---|")
    for path in args.runs:
        print(row(path, load(path), args.blocks))


if __name__ == "__main__":
    main()
