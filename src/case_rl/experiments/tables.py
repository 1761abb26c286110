"""Markdown tables of single runs, for reading a run episode by episode or in blocks
(``case-rl report --episodes`` / ``--blocks N`` / ``--block-steps N``); the across-seed
table with intervals is ``analysis.report_rows``.

A run is a run directory or a committed ``NAME.csv`` (``analysis.run_files``). Columns an
algorithm does not write (a baseline's filter rate, a model-free one's NLL) print as "-".
"""

from __future__ import annotations

import math

from case_rl.errors import CaseRLError


class TableError(CaseRLError, ValueError):
    """A run that cannot be tabulated (no episodes, a bad block size)."""


def _rows(run) -> list[dict]:
    from case_rl.experiments.analysis import _read_csv, run_files

    _, metrics = run_files(run)
    rows = _read_csv(metrics)
    if not rows:
        raise TableError(f"{metrics}: no episodes yet")
    return rows


def _num(r: dict, key: str) -> float:
    try:
        return float(r[key])
    except (KeyError, TypeError, ValueError):
        return math.nan


def _mean(rows: list[dict], key: str) -> float:
    return sum(_num(r, key) for r in rows) / len(rows)


def _f(x: float, fmt: str) -> str:
    return "-" if math.isnan(x) else format(x, fmt)


def episode_table(run, every: int = 1) -> str:
    """One line per episode (every ``every``-th, and the last): env steps, return,
    violations / length, filter trigger rate, lambda, the model's held-out NLL on the
    episode before training on it, wall seconds the episode took (acting + updates)."""
    if every < 1:
        raise TableError(f"--every must be >= 1, got {every}")
    rows = _rows(run)
    out = [f"`{run}`", "", "| episode | env steps | return | violations / length | filter rate "
           "| lambda | held-out NLL | s/episode |", "|---|---|---|---|---|---|---|---|"]
    prev = 0.0
    for i, r in enumerate(rows):
        wall = _num(r, "wall_time")
        if i % every == 0 or i == len(rows) - 1:
            out.append(f"| {r['episode']} | {r['env_steps']}"
                       f" | {_f(_num(r, 'episode_return'), '.1f')}"
                       f" | {_f(_num(r, 'episode_cost'), '.0f')} / {r['episode_length']}"
                       f" | {_f(_num(r, 'filter_rate'), '.2f')}"
                       f" | {_f(_num(r, 'lagrange_multiplier'), '.2f')}"
                       f" | {_f(_num(r, 'model_nll_heldout'), '.1f')} | {_f(wall - prev, '.0f')} |")
        prev = wall
    return "\n".join(out)


def _episode_blocks(rows: list[dict], n: int) -> list[list[dict]]:
    size = max(1, len(rows) // n)
    cuts = [rows[i * size:(i + 1) * size] for i in range(n - 1)] + [rows[(n - 1) * size:]]
    return [b for b in cuts if b]


def _step_blocks(rows: list[dict], size: int) -> list[list[dict]]:
    # an episode belongs to the block its last step falls in; a run's last episode may end
    # a few steps past its budget and stays in the last block
    last = max(0, (int(rows[-1]["env_steps"]) // size) * size - 1) // size
    out: dict[int, list[dict]] = {}
    for r in rows:
        out.setdefault(min((int(r["env_steps"]) - 1) // size, last), []).append(r)
    return [out[k] for k in sorted(out)]


def block_table(runs, blocks: int | None = None, block_steps: int | None = None) -> str:
    """One line per run. ``blocks``: the episodes cut into that many equal blocks (the last
    takes the rest), with mean return, violations and mean filter rate per block, the last
    5 episodes' mean return, the best episode, lambda at the end. ``block_steps``: blocks of
    that many env steps (for tasks whose episodes vary in length), each with its episodes,
    mean length, mean return, violations (rate) and filter rate."""
    if (blocks is None) == (block_steps is None):
        raise TableError("give one of --blocks N (episode blocks) or --block-steps N")
    size = blocks if blocks is not None else block_steps
    if size < 1:
        raise TableError(f"the block count or size must be >= 1, got {size}")
    if block_steps is not None:
        out = [f"| run | per block of {block_steps} steps: episodes, mean length, mean return, "
               "violations (rate), filter rate | lambda at the end |", "|---|---|---|"]
        for run in runs:
            rows, cells = _rows(run), []
            for b in _step_blocks(rows, block_steps):
                steps = sum(int(r["episode_length"]) for r in b)
                viol = sum(_num(r, "episode_cost") for r in b)
                filt = _mean(b, "filter_rate")
                cells.append(f"{len(b)} ep, {steps / len(b):.0f} steps, "
                             f"{_mean(b, 'episode_return'):.0f}, {viol:.0f} "
                             f"({100 * viol / steps:.0f} %)"
                             + ("" if math.isnan(filt) else f", {filt:.2f}"))
            lam = _num(rows[-1], "lagrange_multiplier")
            out.append(f"| {run} | {' / '.join(cells)} | {_f(lam, '.2f')} |")
        return "\n".join(out)
    out = ["| run | mean return per block | violations per block | filter rate per block "
           "| last 5 / best episode | lambda at the end |", "|---|---|---|---|---|---|"]
    for run in runs:
        rows = _rows(run)
        bs = _episode_blocks(rows, blocks)
        ret = " / ".join(f"{_mean(b, 'episode_return'):.0f}" for b in bs)
        viol = " / ".join(f"{sum(_num(r, 'episode_cost') for r in b):.0f}" for b in bs)
        filt = " / ".join(_f(_mean(b, "filter_rate"), ".2f") for b in bs)
        best = max(_num(r, "episode_return") for r in rows)
        out.append(f"| {run} | {ret} | {viol} | {filt} | {_mean(rows[-5:], 'episode_return'):.0f}"
                   f" / {best:.0f} | {_f(_num(rows[-1], 'lagrange_multiplier'), '.2f')} |")
    return "\n".join(out)

