"""``case-rl sweep``: methods x tasks x seeds on Ray, one run directory per combination.

Algorithms and presets are those of ``case_rl.algos`` (``case-rl algos``).
``OUT/{algo}/{task}/s{seed}`` holds an ordinary ``case-rl train`` run. Started again, the
same sweep skips finished runs (``final_params.eqx`` present and the step budget reached)
and resumes interrupted ones from their checkpoints, so a dead machine costs at most the
episodes since each run's last checkpoint. Ray is an optional extra:
``pip install 'case-rl[sweep]'``; ``--address`` joins an existing cluster.
"""

from __future__ import annotations

import csv
from pathlib import Path


def run_status(run_dir: Path, total_steps: int) -> str:
    """``done``, ``resume`` (a checkpoint to continue from) or ``new``."""
    from case_rl.training.checkpoint import find

    metrics = run_dir / "metrics.csv"
    if (run_dir / "final_params.eqx").exists() and metrics.exists():
        with metrics.open() as f:
            rows = list(csv.DictReader(f))
        try:
            finished = bool(rows) and int(rows[-1]["env_steps"]) >= total_steps
        except (TypeError, ValueError):  # a row cut short: resuming rewrites the metrics
            finished = False
        if finished:
            return "done"
    return "resume" if find(run_dir) is not None else "new"


def plan(algos, tasks, seeds, steps: int | None, out: Path, overrides=()):
    """[(run_dir, config, status)] for the grid; errors before anything starts."""
    from case_rl.algos import default_config, resolve
    from case_rl.config import ConfigError
    from case_rl.envs import get_spec

    resolved = {a: resolve(a) for a in algos}  # unknown names: error before anything runs
    for t in tasks:
        get_spec(t)
    jobs = []
    for algo in algos:
        for task in tasks:
            for seed in seeds:
                base, preset = resolved[algo]
                named = [f"train.preset={algo}"] if algo != base else []
                sets = [f"train.task={task}", f"train.seed={seed}", *preset, *named,
                        *overrides]
                if steps is not None:
                    sets.append(f"train.total_steps={steps}")
                cfg = default_config(base).with_overrides(sets)
                run_dir = out / algo / task / f"s{seed}"
                jobs.append((run_dir, cfg, run_status(run_dir, cfg.train.total_steps)))
    stale = [f"{d}: {changed_keys(d, c)}" for d, c, s in jobs
             if s != "new" and changed_keys(d, c)]
    if stale:
        raise ConfigError(
            "the sweep asks for settings that runs already in its directory did not run "
            "with (key: in the run -> asked for); nothing was started: " + "; ".join(stale)
            + ". Give the sweep a new --out for the new settings, or drop the --set that "
            "differs")
    return jobs


def changed_keys(run_dir: Path, cfg) -> str:
    """The keys where ``run_dir``'s own config.json differs from ``cfg`` ("" if none; the
    step budget may grow)."""
    import json

    path = run_dir / "config.json"
    try:
        saved = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        return f"its config.json cannot be read ({e})"
    diff = cfg.differences(saved)
    return ", ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in diff.items())


def train_one(run_dir: str, cfg_dict: dict, resume: bool) -> str:
    """One grid cell, in a Ray worker (or in-process)."""
    from case_rl.algos import config_from_dict
    from case_rl.training.trainer import Trainer

    cfg = config_from_dict(cfg_dict)
    # a cell without a checkpoint has nothing to resume: what a killed attempt of this
    # sweep left there (config, a few metrics rows) is replaced
    Trainer(cfg, run_dir, show_progress=False).train(resume=resume, overwrite=not resume)
    return run_dir


def sweep(algos, tasks, seeds, steps=None, out="sweeps/default", address=None,
          cpus_per_run: float = 1.0, gpus_per_run: float = 0.0, overrides=(),
          log=print) -> list[tuple[str, str]]:
    """Runs the grid; returns [(run_dir, what happened)]."""
    import ray

    out = Path(out)
    jobs = plan(algos, tasks, seeds, steps, out, overrides)
    todo = [(d, c, s) for d, c, s in jobs if s != "done"]
    result = [(str(d), "skipped (finished)") for d, _, s in jobs if s == "done"]
    for d, _, s in jobs:
        log(f"{'skip' if s == 'done' else s:>6}  {d}")
    if not todo:
        return result
    ray.init(address=address, include_dashboard=False, ignore_reinit_error=True,
             log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run)(train_one)
        refs = {remote.remote(str(d), c.to_dict(), s == "resume"): (d, s) for d, c, s in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            d, s = refs[ready[0]]
            try:
                ray.get(ready[0])
                what = "resumed and finished" if s == "resume" else "finished"
            except ray.exceptions.RayError as e:  # report, keep the other runs going
                what = f"failed: {e}"
            log(f"{what}: {d}")
            result.append((str(d), what))
    finally:
        ray.shutdown()
    return result
