"""Resident memory over a long run: it must stay flat once the replay buffer is full.

    python scripts/memory_run.py OUT_DIR [--steps 100000] [--capacity 20000]

Trains sac-lag on examples/point_env.py (a fast task: 100-step episodes) with a buffer of
``--capacity`` transitions for ``--steps`` env steps (one update per 4 steps, to keep the
run short; memory does not depend on the update count), then plots ``rss_mb`` (logged
every episode) against env steps to docs/perf/memory-flat.png and prints its growth after
the buffer filled.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--capacity", type=int, default=20_000)
    ap.add_argument("--figure", default=str(ROOT / "docs" / "perf" / "memory-flat"))
    args = ap.parse_args()
    out = Path(args.out)
    if not (out / "metrics.csv").exists():
        subprocess.run([sys.executable, "-m", "case_rl.cli", "train", "--algo", "sac-lag",
                        "--task", "examples.point_env:make_env", "--steps", str(args.steps),
                        "--quiet", "--out", str(out), "--overwrite",
                        "--set", f"train.buffer_capacity={args.capacity}",
                        "--set", "train.updates_per_step=0.25",
                        "--set", "train.checkpoint_every=50"], check=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    with (out / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["env_steps"]) for r in rows]
    rss = [float(r["rss_mb"]) for r in rows]
    full = [m for s, m in zip(steps, rss) if s >= args.capacity]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(steps, rss)
    ax.axvline(args.capacity, color="grey", ls="--", label="buffer full")
    ax.set_xlabel("env steps")
    ax.set_ylabel("anonymous resident memory (MB)")
    ax.set_title(f"sac-lag, point env, buffer {args.capacity}")
    ax.legend()
    fig.tight_layout()
    Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure + ".png", dpi=120)
    print(f"after the buffer filled: {full[0]:.0f} MB at {args.capacity} steps, "
          f"{full[-1]:.0f} MB at {steps[-1]} steps (max {max(full):.0f}, growth "
          f"{full[-1] - full[0]:+.0f} MB); figure {args.figure}.png")


if __name__ == "__main__":
    main()
