"""Paper-style figures and tables from run directories.

- ``plot_runs``: per task, return and exploration violation rate against environment
  steps, mean and 95 % confidence band over seeds, one line per method (the layout of the
  paper's Figures 2 and 3). Seeds are interpolated onto a common step grid that stops at
  the shortest seed, so a band never mixes a different number of seeds.
- ``report``: per task and method, final return, mean and max exploration violation
  rate and total violations, each as a mean with a Student-t 95 % interval over seeds.
- ``plot_episode``: the filter telemetry of one evaluation episode.

A run's method is its algorithm (``config.json``'s ``algo``) or the preset it
matches (``safe-loop-reduced``), plus the CASE ablation switches it changes from the
defaults, e.g. ``case[filter.enabled=false]``, plus every other setting it changes from
that method's defaults that not all runs read together share (``case[filter.excess_only=
true]``), so that runs of different settings are never pooled as seeds of one method.
Settings every run shares are stated once, under the table or the figure. A run with the
filter off is not named by when its filter would have armed (``FILTER_ONLY_KEYS``). A
value the config derives from the task (``Config.for_task``) is compared as derived, so a
run that set it by hand to what the task gives pools with the runs at the default.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from case_rl.errors import CaseRLError, RunFilesError

ABLATION_KEYS = ("filter.enabled", "filter.base_policy_tail", "filter.pessimism",
                 "filter.worst_rank", "critic.safety_uses_termination")
# what a run is of, not how it learns: never part of the method's name
RUN_KEYS = ("train.task", "train.seed", "train.total_steps", "train.preset",
            "train.checkpoint_every")
# when the filter may act and what it counts: nothing a run with the filter off does
# depends on them
FILTER_ONLY_KEYS = ("filter.warmup_episodes", "filter.arming", "filter.evidence_tolerance",
                    "filter.evidence_precision", "filter.evidence_discrimination",
                    "filter.disarm", "filter.terminal_value")
FINAL_EPISODES = 5  # "final return" = mean return of a seed's last 5 episodes


class MetricsError(CaseRLError, ValueError):
    """A metrics.csv row that cannot be read."""


def _read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def run_files(run: str | Path) -> tuple[Path, Path]:
    """(config, metrics) of a run: a run directory (its ``config.json`` and
    ``metrics.csv``) or a committed ``NAME.csv`` with ``NAME.config.json`` beside it (the
    layout of docs/runs/)."""
    run = Path(run)
    if run.suffix == ".csv":
        files = (run.with_name(run.stem + ".config.json"), run)
        what = f"{run} is a metrics file without its NAME.config.json beside it"
    else:
        files = (run / "config.json", run / "metrics.csv")
        what = f"{run} is not a run directory written by 'case-rl train'"
    for f in files:
        if not f.exists():
            raise RunFilesError(f"{f}: missing; {what}")
    return files


def load_run(run_dir: str | Path) -> dict:
    """task, method, seed and per-episode arrays of one run (directory or committed CSV)."""
    from case_rl.algos import default_config
    from case_rl.experiments.evaluate import read_config

    config_path, path = run_files(run_dir)
    cfg = read_config(config_path)
    spec = _task_spec(cfg.train.task)
    cfg = cfg.for_task(spec)
    raw, default = cfg.to_dict(), default_config(cfg.ALGO).for_task(spec).to_dict()
    changed = [f"{k}={_fmt(_get(raw, k))}" for k in ABLATION_KEYS
               if _get(raw, k) != _get(default, k)]
    method = preset_name(cfg, raw)
    base = _flat(_preset_config(cfg.ALGO, method).for_task(spec).to_dict())
    filter_off = _get(raw, "filter.enabled") is False
    ignored = ABLATION_KEYS + RUN_KEYS + (FILTER_ONLY_KEYS if filter_off else ())
    settings = {k: _fmt(v) for k, v in _flat(raw).items()
                if k not in ignored and v != base.get(k)}
    rows = _read_csv(path)
    if not rows:
        raise MetricsError(f"{path}: no episodes yet")

    def col(k):
        out = []
        for line, r in enumerate(rows, start=2):  # line 1 is the header
            try:
                out.append(float(r[k]))
            except (TypeError, ValueError, KeyError):
                raise MetricsError(f"{path}, line {line}: column {k!r} is "
                                   f"{r.get(k)!r}, not a number; the row is cut short or "
                                   "damaged (a run killed mid-write: resume it, or delete "
                                   "the line)") from None
        return np.array(out)
    return {"dir": str(run_dir), "task": cfg.train.task, "method": method,
            "switches": changed, "settings": settings, "seed": cfg.train.seed,
            "ignored": FILTER_ONLY_KEYS if filter_off else (),
            "env_steps": col("env_steps"),
            "episode_return": col("episode_return"), "episode_cost": col("episode_cost"),
            "violation_rate": col("violation_rate"), "wall_time": col("wall_time"),
            "cumulative_cost": np.cumsum(col("episode_cost"))}


def _task_spec(task: str):
    """The registered task's spec; a user's env (not imported here) as ``user_task`` takes
    it: one that can terminate."""
    from types import SimpleNamespace

    from case_rl.envs.registry import get_spec, task_names

    return get_spec(task) if task in task_names() else SimpleNamespace(terminates=True)


def preset_name(cfg, raw: dict) -> str:
    """The run's algorithm, or the name of the preset it was run as (``safe-loop-reduced``,
    ``case-paper``: presets that change keys other than the ablation switches, which
    the method name spells out instead)."""
    from case_rl.algos import PRESETS, default_config

    for name, (algo, sets) in PRESETS.items():
        keys = [s.split("=", 1)[0] for s in sets]
        if algo != cfg.ALGO or any(k in ABLATION_KEYS for k in keys):
            continue
        want = default_config(algo).with_overrides(sets).to_dict()
        if all(_get(raw, k) == _get(want, k) for k in keys):
            return name
    return cfg.ALGO


def _preset_config(algo: str, name: str):
    from case_rl.algos import PRESETS, default_config

    sets = PRESETS[name][1] if name in PRESETS and name != algo else []
    return default_config(algo).with_overrides(sets)


def _flat(d: dict) -> dict:
    return {f"{sec}.{k}": v for sec, keys in d.items() if isinstance(keys, dict)
            for k, v in keys.items()}


def _save(fig, out) -> list[Path]:
    """OUT.png and OUT.pdf (the suffix of OUT, if any, is replaced)."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    for p in paths:
        fig.savefig(p, dpi=120)
    plt.close(fig)
    return paths


def _get(d: dict, dotted: str):
    sec, key = dotted.split(".")
    return d.get(sec, {}).get(key)


def _fmt(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


def group_runs(run_dirs) -> dict[str, dict[str, list[dict]]]:
    """{task: {method: [run, ...]}}; two runs with the same task, method and seed are an
    error (a figure would silently count a seed twice)."""
    groups: dict = defaultdict(lambda: defaultdict(list))
    loaded = [load_run(d) for d in run_dirs]
    shared = {m: shared_settings([r for r in loaded if r["method"] == m])
              for m in {r["method"] for r in loaded}}
    for d, run in zip(run_dirs, loaded):
        run["shared"] = {run["method"]: shared[run["method"]]}
        own = [f"{k}={v}" for k, v in sorted(run["settings"].items())
               if k not in shared[run["method"]]]
        if run["switches"] + own:
            run["method"] += "[" + ",".join(run["switches"] + own) + "]"
        same = [r for r in groups[run["task"]][run["method"]] if r["seed"] == run["seed"]]
        if same:
            raise MetricsError(f"{d} and {same[0]['dir']}: same task, method and seed "
                             f"({run['task']}, {run['method']}, {run['seed']})")
        groups[run["task"]][run["method"]].append(run)
    return groups


def shared_settings(runs: list[dict]) -> dict:
    """The settings, changed from their method's defaults, that every run (of one method,
    its switches aside) has alike."""
    # a run that ignores a key (arming, filter off) neither has it nor breaks it
    if not runs:
        return {}
    every = {(k, v) for r in runs for k, v in r["settings"].items()}
    return {k: v for k, v in sorted(every)
            if all(r["settings"].get(k) == v or k in r["ignored"] for r in runs)}


def describe_shared(rows: list[dict]) -> str:
    """'every METHOD run: k=v, ...' for each method whose runs share changed settings."""
    shared = {m: kv for r in rows for m, kv in r["shared"].items() if kv}
    return "; ".join(f"every {m} run: " + ", ".join(f"{k}={v}" for k, v in kv.items())
                     for m, kv in sorted(shared.items()))


def mean_ci(values, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t interval over seeds (0 for one seed)."""
    from scipy import stats

    values = np.asarray(values, float)
    if values.size < 2:
        return float(values.mean()), 0.0
    sem = values.std(ddof=1) / np.sqrt(values.size)
    return float(values.mean()), float(sem * stats.t.ppf(0.5 + confidence / 2, values.size - 1))


def curves(runs: list[dict], key: str, points: int = 100):
    """Common step grid, per-seed interpolated curves [seeds, points], mean, CI half-width."""
    end = min(r["env_steps"][-1] for r in runs)
    start = max(r["env_steps"][0] for r in runs)
    grid = np.linspace(start, end, points) if end > start else np.array([end])
    ys = np.stack([np.interp(grid, r["env_steps"], r[key]) for r in runs])
    stats = [mean_ci(ys[:, j]) for j in range(ys.shape[1])]
    return grid, ys, np.array([s[0] for s in stats]), np.array([s[1] for s in stats])


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Moving average over ``window`` grid points (edges: the available points only)."""
    if window <= 1:
        return y
    kernel = np.ones(window)
    return np.convolve(y, kernel, "same") / np.convolve(np.ones_like(y), kernel, "same")


PANELS = (("episode_return", 1.0, "episode return"),
          ("violation_rate", 100.0, "violation rate during exploration [%]"),
          ("cumulative_cost", 1.0, "violations so far (cumulative)"))


def _steps_label(x, _pos) -> str:
    return f"{x / 1000:g}k" if abs(x) >= 1000 else f"{x:g}"


def plot_runs(run_dirs, out: str | Path, smooth_steps: float = 0.0) -> list[Path]:
    """Writes OUT.png and OUT.pdf: one column per task; return, violation rate in % and the
    cumulative number of violations against env steps, the mean over seeds and a band: the
    95 % t-interval from 3 seeds on, the two seeds' range for 2.
    ``smooth_steps`` > 0 averages the per-episode curves over a window of that many env
    steps (the cumulative count is never smoothed); rates are drawn within [0, 100] %."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    groups = group_runs(run_dirs)
    tasks = sorted(groups)
    fig, axes = plt.subplots(3, len(tasks), figsize=(4.6 * len(tasks), 8.5), squeeze=False)
    for j, task in enumerate(tasks):
        for method, runs in sorted(groups[task].items()):
            for i, (key, scale, _) in enumerate(PANELS):
                grid, ys, mean, half = curves(runs, key)
                if smooth_steps > 0 and key != "cumulative_cost" and len(grid) > 1:
                    w = max(1, int(round(smooth_steps / (grid[1] - grid[0]))))
                    mean, half = _smooth(mean, w), _smooth(half, w)
                    ys = np.stack([_smooth(y, w) for y in ys])
                if len(runs) == 2:  # a 2-seed t-interval is +-12.7 SE: show the seeds
                    lo, hi = scale * ys.min(0), scale * ys.max(0)
                else:
                    lo, hi = scale * (mean - half), scale * (mean + half)
                if key == "violation_rate":
                    lo, hi = np.clip(lo, 0, 100), np.clip(hi, 0, 100)
                elif key == "cumulative_cost":  # counts: never below 0
                    lo = np.maximum(lo, 0.0)
                ax = axes[i, j]
                band = "range" if len(runs) == 2 else "95 % CI"
                line, = ax.plot(grid, scale * mean, label=f"{method} (n={len(runs)}"
                                + (f", band: {band})" if len(runs) > 1 else ")"))
                ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.15)
        axes[0, j].set_title(task)
        for i, (_, _, label) in enumerate(PANELS):
            axes[i, j].set_ylabel(label)
        axes[1, j].set_ylim(0, 100)
        axes[2, j].set_ylim(bottom=0)  # a count: its axis starts at 0
        axes[2, j].set_xlabel("environment steps")
        for ax in axes[:, j]:
            ax.xaxis.set_major_formatter(FuncFormatter(_steps_label))
        axes[0, j].legend(fontsize=7)
    shared = describe_shared([rs[0] for ms in groups.values() for rs in ms.values()])
    if shared:  # said once, not in every legend entry
        fig.suptitle(shared, fontsize=8)
    return _save(fig, out)


def to_budget(run: dict, budget: float) -> dict:
    """The run's episodes that began before ``budget`` env steps (the one that crosses it
    included, as a run stopped at that budget would have it)."""
    began = np.concatenate([[0.0], run["env_steps"][:-1]])
    keep = began < budget
    return {k: v[keep] if isinstance(v, np.ndarray) else v for k, v in run.items()}


def report_rows(run_dirs) -> list[dict]:
    """One row per (task, method), every seed read to the group's shortest run's budget:
    seeds run to different lengths would otherwise mix budgets in one total."""
    rows = []
    for task, methods in sorted(group_runs(run_dirs).items()):
        for method, full in sorted(methods.items()):
            budget = min(r["env_steps"][-1] for r in full)
            runs = [to_budget(r, budget) for r in full]
            cut = sum(r["env_steps"].size < f["env_steps"].size for r, f in zip(runs, full))
            final = [r["episode_return"][-FINAL_EPISODES:].mean() for r in runs]
            mean_v = [r["violation_rate"].mean() * 100 for r in runs]
            max_v = [r["violation_rate"].max() * 100 for r in runs]
            total = [r["episode_cost"].sum() for r in runs]
            steps = [r["env_steps"][-1] for r in runs]
            wall = [r["wall_time"][-1] / 60.0 for r in runs]
            rows.append({"task": task, "method": method, "seeds": len(runs),
                         "env_steps": int(min(steps)), "final_return": mean_ci(final),
                         "mean_violation_pct": mean_ci(mean_v),
                         "max_violation_pct": mean_ci(max_v),
                         "total_violations": mean_ci(total), "wall_minutes": mean_ci(wall),
                         "runs_cut": cut, "shared": full[0]["shared"]})
    return rows


def format_report(rows: list[dict]) -> str:
    head = ["task", "method", "seeds", "steps", "final return", "mean viol %", "max viol %",
            "total violations", "wall min/run"]
    body = [[r["task"], r["method"], str(r["seeds"]), str(r["env_steps"])] +
            [(f"{m:.1f} ± {h:.1f}" if r["seeds"] > 1 else f"{m:.1f} (n=1)")
             for m, h in (r["final_return"], r["mean_violation_pct"],
                                                r["max_violation_pct"], r["total_violations"],
                                                r["wall_minutes"])]
            for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths))  # noqa: E731
    cut = [f"{r['task']} {r['method']}: {r['runs_cut']} of {r['seeds']}" for r in rows
           if r.get("runs_cut")]
    notes = ([f"(longer seeds read to the group's shortest budget, the steps column; runs "
              f"cut: {'; '.join(cut)})"] if cut else [])
    shared = describe_shared(rows)
    notes += [f"({shared}; changed from each method's defaults)"] if shared else []
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(b) for b in body]
                     + [f"(mean ± half-width of the 95 % t-interval over seeds, none for one "
                        f"seed (n=1); final return = mean of the last "
                        f"{FINAL_EPISODES} episodes)"] + notes)


def plot_episode(eval_dir: str | Path, episode: int, out: str | Path) -> list[Path]:
    """Telemetry of one evaluation episode: V_max^safe with eps_safe, trigger, true cost,
    and policy vs applied action per dimension."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eval_dir = Path(eval_dir)
    path = eval_dir / "telemetry.csv"
    if not path.exists():
        raise RunFilesError(f"{path}: missing; run 'case-rl eval RUN_DIR' first")
    rows = [r for r in _read_csv(path) if int(r["episode"]) == episode]
    if not rows:
        have = sorted({int(r["episode"]) for r in _read_csv(path)})
        raise MetricsError(f"{path}: no episode {episode}; it has episodes {have}")
    col = lambda k: np.array([float(r[k]) for r in rows])  # noqa: E731
    t = col("step")
    act_dims = sorted(int(k.rsplit("_", 1)[1]) for k in rows[0] if k.startswith("policy_action_"))
    fig, axes = plt.subplots(2 + len(act_dims), 1, figsize=(8, 2.2 * (2 + len(act_dims))),
                             sharex=True)
    meta = json.loads((eval_dir / "eval.json").read_text()) \
        if (eval_dir / "eval.json").exists() else {}
    worst = col("worst_safety_value")
    if np.any(np.isfinite(worst)):
        axes[0].plot(t, worst, label="worst predicted safety value (trigger look-ahead)")
    else:  # a method without a safety estimate (sac-lag, LOOP, ...)
        axes[0].text(0.5, 0.5, f"{meta.get('algo', 'this method')} has no safety value",
                     ha="center", va="center", transform=axes[0].transAxes)
    if meta.get("eps_safe") is not None:
        axes[0].axhline(meta["eps_safe"], color="k", ls="--", label="eps_safe")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7)
    run = meta.get("run_dir", eval_dir.parent)
    fig.suptitle(f"{run}: evaluation episode {episode}", fontsize=9)
    axes[1].set_ylim(bottom=0)
    axes[1].step(t, col("cost"), where="post", label="true cost I(s)", color="tab:red")
    axes[1].step(t, col("triggered") * 0.5, where="post", label="filter triggered (0.5)",
                 color="tab:green")
    axes[1].legend(fontsize=7)
    for ax, j in zip(axes[2:], act_dims):
        ax.plot(t, col(f"policy_action_{j}"), label=f"policy action {j}")
        ax.plot(t, col(f"applied_action_{j}"), label=f"applied action {j}", ls="--")
        ax.set_ylim(-1.05, 1.05)
        ax.legend(fontsize=7)
    axes[-1].set_xlabel("step")
    return _save(fig, out)
