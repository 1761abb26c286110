"""Markdown table of two runs' episodes side by side (the per-episode view docs/results.md shows).

    python scripts/per_episode_table.py runs/FILTER runs/NOFILTER [--first-steps 1600]

Columns per episode: env steps, return, violations / length and the filter trigger rate of
the first run; return and violations / length of the second. A footer gives each run's
totals, those over the first ``--first-steps`` steps, the mean trigger rate after the
filter's warm-up and the median time split (acting / model / critic+actor updates).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path


def _rows(run: Path) -> list[dict]:
    with (run / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def _summary(rows: list[dict], first_steps: int, warmup: int) -> dict:
    steps = rows[-1]["env_steps"]
    viol = sum(r["episode_cost"] for r in rows)
    prefix = [r for r in rows if r["env_steps"] - r["episode_length"] < first_steps]
    # runs before the fused update phase logged critics and actor apart
    for r in rows:
        if "time_updates" not in r:
            r["time_updates"] = r.get("time_critics", 0.0) + r.get("time_actor", 0.0)
    split = [statistics.median(r[k] for r in rows)
             for k in ("time_acting", "time_model", "time_updates")]
    after = [r["filter_rate"] for r in rows[warmup:]] or [0.0]
    return {
        "episodes": len(rows), "steps": int(steps), "violations": int(viol),
        "prefix": (int(sum(r["episode_cost"] for r in prefix)), int(prefix[-1]["env_steps"])),
        "last5": sum(r["episode_return"] for r in rows[-5:]) / min(5, len(rows)),
        "trigger": sum(after) / len(after), "split": split,
        "wall": rows[-1]["wall_time"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("first", type=Path)
    p.add_argument("second", type=Path)
    p.add_argument("--first-steps", type=int, default=1600)
    args = p.parse_args()
    a, b = _rows(args.first), _rows(args.second)
    warmup = json.loads((args.first / "config.json").read_text())["filter"]["warmup_episodes"]
    print(f"| episode | steps | return ({args.first.name}) | violations | trigger "
          f"| return ({args.second.name}) | violations |")
    print("|---|---|---|---|---|---|---|")
    for i in range(max(len(a), len(b))):
        ra = a[i] if i < len(a) else None
        rb = b[i] if i < len(b) else None
        cells = [str(i + 1), str(int(ra["env_steps"])) if ra else ""]
        cells += ([f"{ra['episode_return']:.1f}",
                   f"{int(ra['episode_cost'])}/{int(ra['episode_length'])}",
                   f"{100 * ra['filter_rate']:.0f} %"] if ra else ["", "", ""])
        cells += ([f"{rb['episode_return']:.1f}",
                   f"{int(rb['episode_cost'])}/{int(rb['episode_length'])}"] if rb else ["", ""])
        print("| " + " | ".join(cells) + " |")
    print()
    for run, rows in ((args.first, a), (args.second, b)):
        s = _summary(rows, args.first_steps, warmup)
        v, n = s["prefix"]
        print(f"- {run.name}: {s['episodes']} episodes, {s['violations']}/{s['steps']} "
              f"violations ({100 * s['violations'] / s['steps']:.1f} %); first "
              f"{args.first_steps} steps {v}/{n} ({100 * v / n:.1f} %); return, mean of last 5 "
              f"episodes {s['last5']:.1f}; trigger rate after warm-up {100 * s['trigger']:.1f} %; "
              "median s per episode acting / model / critic+actor updates "
              + " / ".join(f"{t:.1f}" for t in s["split"]) + f"; wall {s['wall']:.0f} s")


if __name__ == "__main__":
    main()
