"""metrics.csv (one row per episode), TensorBoard events (tensorboardX) and a rich progress bar."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from case_rl.errors import MissingDependencyError


def _upgrade(row: dict) -> dict:
    """A row written before the update pairs were fused: its time_critics + time_actor
    become time_updates (their sum is what that column measures)."""
    if "time_updates" not in row and "time_critics" in row and "time_actor" in row:
        row = dict(row)
        try:
            row["time_updates"] = float(row.pop("time_critics")) + float(row.pop("time_actor"))
        except ValueError:
            row["time_updates"] = ""
    return row


class RunLogger:
    def __init__(self, out_dir: Path, columns: list[str], cfg, tensorboard: bool,
                 resume_rows: int = 0, wandb: bool = False, resume_step: int | None = None):
        self.out_dir, self.columns, self.cfg = Path(out_dir), columns, cfg
        (self.out_dir / "config.json").write_text(cfg.to_json())
        path = self.out_dir / "metrics.csv"
        rows = []
        if resume_rows and path.exists():
            # drop rows written after the checkpoint: a resumed run never duplicates a row
            with path.open() as f:
                rows = [_upgrade(r) for r in csv.DictReader(f)
                        if int(r["episode"]) <= resume_rows]
        self._file = path.open("w", newline="")
        # a resumed run's rows may hold columns of an older version: they are dropped
        self._csv = csv.DictWriter(self._file, fieldnames=columns, extrasaction="ignore")
        self._csv.writeheader()
        for r in rows:
            self._csv.writerow(r)
        self._file.flush()
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter
            # on resume, TensorBoard drops the points an earlier process wrote after the
            # checkpoint (purge_step): they are written again, once
            self._tb = SummaryWriter(str(self.out_dir / "tensorboard"), purge_step=(
                None if resume_step is None else resume_step + 1))
        self._wandb = _start_wandb(self.out_dir, cfg) if wandb else None

    def write(self, row: dict) -> None:
        self._csv.writerow({k: row.get(k, float("nan")) for k in self.columns})
        self._file.flush()
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("episode", "env_steps") and isinstance(v, (int, float)) \
                        and math.isfinite(v):
                    self._tb.add_scalar(k, v, row["env_steps"])
        if self._wandb is not None:
            self._wandb.log({k: v for k, v in row.items() if isinstance(v, (int, float))},
                            step=int(row["env_steps"]))

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()

    def progress(self, total: int, done: int, enabled: bool) -> EpisodeProgress:
        return EpisodeProgress(total, done, enabled, getattr(self.cfg, "ALGO", "") or "run")


def _start_wandb(out_dir: Path, cfg):
    """Weights & Biases, only when asked for (``--wandb``); one run id per run directory,
    kept in ``wandb_id`` so that a resumed run continues the same W&B run."""
    try:
        import wandb
    except ImportError:
        raise MissingDependencyError("--wandb needs Weights & Biases: pip install wandb (it "
                                     "is not a dependency of case-rl)") from None
    id_file = out_dir / "wandb_id"
    run_id = id_file.read_text().strip() if id_file.exists() else wandb.util.generate_id()
    id_file.write_text(run_id)
    return wandb.init(project="case-rl", name=out_dir.name, id=run_id, resume="allow",
                      dir=str(out_dir), config=cfg.to_dict())


class EpisodeProgress:
    """Live bar: episode, return, violation rate, filter trigger rate, lambda."""

    def __init__(self, total: int, done: int, enabled: bool, label: str = "case"):
        self.enabled = enabled
        self.bar = Progress(
            TextColumn(f"[bold]{label}"), BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
            # rate over the whole run: episodes take longer than rich's 30 s window,
            # which left the ETA blank
            speed_estimate_period=1e9, disable=not enabled)
        self.task = self.bar.add_task("train", total=total, completed=done, info="")

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        self.bar.__exit__(*exc)

    def advance(self, row: dict) -> None:
        # the trigger rate once a safety mechanism has acted: methods without one (sac-lag,
        # LOOP) would otherwise show "filter 0.0%" for a whole run
        self.filter_seen = getattr(self, "filter_seen", False) or row["filter_rate"] > 0
        info = (f"ep {row['episode']} | return {row['episode_return']:.1f} | "
                f"viol {100 * row['violation_rate']:.1f}% | "
                + (f"filter {100 * row['filter_rate']:.1f}% | " if self.filter_seen else "")
                + (f"lambda {lam:.3f}"
                   if isinstance(lam := row["lagrange_multiplier"], float) else "no lambda"))
        self.bar.update(self.task, completed=min(row["env_steps"], self.bar.tasks[0].total),
                        info=info)
