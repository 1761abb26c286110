"""``case-rl eval``: run a saved agent for evaluation episodes, with filter telemetry.

Writes ``DIR/eval[-TAG]/episodes.csv`` (one row per episode: return, cost, violation
rate, filter rate, frames per second of agent and env together, the median triggered
decision's latency) and ``telemetry.csv`` (one row per step: the worst predicted safety
value V_max^safe along the trigger's look-ahead, whether eq. (4) triggered, the policy
action, the applied action, the true cost). ``case-rl plot-episode`` draws the latter.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import equinox as eqx
import numpy as np

from case_rl.algos import build_agent, config_from_dict
from case_rl.config import ConfigError
from case_rl.envs import get_spec, make
from case_rl.errors import InputError, RunFilesError
from case_rl.training.trainer import UniformPolicy, run_episode


def read_config(path: Path):
    """A run's ``config.json`` as its algorithm's config, or an error naming the file."""
    try:
        raw = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e}); the file is truncated or was "
                          "edited by hand") from None
    try:
        return config_from_dict(raw)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def _recorded_spaces(run_dir: Path, cfg):
    """(obs_dim, act_dim, spec) from the run's ``spaces.json`` without importing the env,
    or None (a run written before it existed, or a known-cost config, which needs the
    task's code)."""
    from types import SimpleNamespace

    path = run_dir / "spaces.json"
    # a method that reads the task's known cost function (cost_source known or auto)
    # needs the task's code: it is imported, never silently replaced
    sources = {sec.get("cost_source") for sec in cfg.to_dict().values() if isinstance(sec, dict)}
    if not path.exists() or sources & {"known", "auto"}:
        return None
    try:
        rec = json.loads(path.read_text())
        if "terminates" not in rec["spec"] and getattr(
                getattr(cfg, "filter", None), "terminal_value", None) == "task":
            return None  # written before the flag: the task's own spec says it
        spec = SimpleNamespace(name=cfg.train.task, state_cost=None, **rec["spec"])
        return int(rec["obs_dim"]), int(rec["act_dim"]), spec
    except (ValueError, KeyError, TypeError) as e:
        raise RunFilesError(f"{path}: damaged ({e}); delete it to read the sizes from the "
                            "env instead") from None


def load_agent(run_dir: str | Path, overrides: list[str] | None = None,
               need_env: bool = True):
    """(agent, cfg) from a run directory: its ``config.json`` and the newest parameters
    (``final_params.eqx`` if the run finished, else its checkpoint). ``need_env`` False
    (export) takes the sizes from ``spaces.json`` and never imports the task's code."""
    from case_rl.training.checkpoint import CheckpointError, find, validate

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFilesError(f"{run_dir}: no such run directory (give one written by "
                            "'case-rl train')")
    cfg_path = run_dir / "config.json"
    if not cfg_path.exists():
        raise RunFilesError(f"{cfg_path}: missing; expected a run directory written by "
                                "'case-rl train'")
    cfg = read_config(cfg_path)
    if overrides:
        cfg = cfg.with_overrides(overrides)
    recorded = None if need_env else _recorded_spaces(run_dir, cfg)
    if recorded is not None:
        obs_dim, act_dim, spec = recorded
    else:
        spec = get_spec(cfg.train.task)
        env = make(cfg.train.task)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = build_agent(cfg, obs_dim, act_dim, spec)
    final, ckpt = run_dir / "final_params.eqx", find(run_dir)
    try:
        if final.exists() and (ckpt is None or final.stat().st_mtime >= ckpt.stat().st_mtime):
            agent.params = eqx.tree_deserialise_leaves(final, agent.params)
        elif ckpt is not None:
            validate(ckpt)
            agent.params, _ = eqx.tree_deserialise_leaves(
                ckpt / "agent.eqx", (agent.params, agent.opt_states))
        else:
            raise RunFilesError(f"{run_dir}: neither final_params.eqx nor a checkpoint")
    except (CheckpointError, FileNotFoundError):
        raise
    except Exception as e:  # wrong shapes / foreign file
        raise CheckpointError(f"{run_dir}: parameters cannot be loaded into this config's "
                              f"agent ({e})") from None
    return agent, cfg


TELEMETRY_COLUMNS = ["episode", "step", "cost", "reward", "triggered", "worst_safety_value"]


def evaluate(run_dir: str | Path, episodes: int = 5, use_filter: bool = True,
             explore: bool = False, seed: int = 1_000_000, tag: str | None = None,
             overrides: list[str] | None = None) -> Path:
    """Runs ``episodes`` episodes (initial states from ``seed + k``, disjoint from the
    training seeds' stream) and writes the two CSVs; returns their directory."""
    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    agent, cfg = load_agent(run_dir, overrides)
    env = make(cfg.train.task)
    act_dim = env.action_space.shape[0]
    name = "eval" + (f"-{tag}" if tag else "") + ("" if use_filter else "-nofilter")
    out = Path(run_dir) / name
    out.mkdir(parents=True, exist_ok=True)
    cols = TELEMETRY_COLUMNS + [f"policy_action_{j}" for j in range(act_dim)] + \
        [f"applied_action_{j}" for j in range(act_dim)]
    rows, tele = [], []
    cap = cfg.train.max_episode_steps or get_spec(cfg.train.task).episode_steps
    for k in range(episodes):
        def telemetry(step, obs, policy_action, applied, res, reward, info, k=k):
            tele.append([k, step, info["cost"], reward, int(bool(res.triggered)),
                         float(res.worst_value), *policy_action, *applied])

        # the trainer's episode loop, its step cap included
        _, st = run_episode(env, agent, seed + k, explore=explore, use_filter=use_filter,
                            max_steps=cap, on_step=telemetry)
        rows.append({"episode": k, "episode_return": st.episode_return,
                     "episode_cost": st.episode_cost, "episode_length": st.episode_length,
                     "violation_rate": st.violation_rate, "filter_rate": st.filter_rate,
                     # exploration frames per second (Table 2): agent and env together;
                     # the first episode's includes JIT compilation
                     "fps": st.episode_length / st.time_acting,
                     "filter_latency_ms": st.filter_latency_ms})
    (out / "eval.json").write_text(json.dumps({
        "run_dir": str(run_dir), "task": cfg.train.task, "episodes": episodes,
        "use_filter": use_filter, "explore": explore, "seed": seed,
        "algo": cfg.ALGO, "eps_safe": getattr(agent, "eps_safe", None)}, indent=1))
    with (out / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with (out / "telemetry.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(tele)
    return out


def summary(out: Path) -> str:
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    ret = np.array([float(r["episode_return"]) for r in rows])
    viol = np.array([float(r["violation_rate"]) for r in rows])
    filt = np.array([float(r["filter_rate"]) for r in rows])
    fps = np.array([float(r["fps"]) for r in rows if "fps" in r])
    spread = f" (sd {ret.std(ddof=1):.1f} over episodes)" if len(ret) > 1 else ""
    # the first episode compiles: its frame rate is left out when there are others
    speed = (f", {np.median(fps[1:] if len(fps) > 1 else fps):.1f} frames/s"
             f"{' (episodes 2-)' if len(fps) > 1 else ' (includes compilation)'}"
             if len(fps) else "")
    return (f"{len(rows)} episodes: mean return {ret.mean():.1f}{spread}, violation rate "
            f"{100 * viol.mean():.1f} %, filter rate {100 * filt.mean():.1f} %{speed} -> {out}")


def random_policy(task: str, episodes: int = 5, seed: int = 100,
                  constant: float | None = None, width: float = 1.0) -> list:
    """EpisodeStats of ``episodes`` episodes (starts from ``seed + k``) of a uniform random
    policy on [-width, width] (the seed episodes' ``train.random_action_range``), or, with
    ``constant``, of holding every action component at +constant in even episodes and
    -constant in odd ones (which actions a joint-target task's constraint allows).
    Through the trainer's episode loop and step cap."""
    if episodes < 1:
        raise InputError(f"episodes must be >= 1, got {episodes}")
    if constant is not None and not -1.0 <= constant <= 1.0:
        raise InputError(f"constant must be in [-1, 1] (the normalised action box), got "
                         f"{constant}")
    if not 0.0 < width <= 1.0:
        raise InputError(f"width must lie in (0, 1] (the half-width in the normalised box), "
                         f"got {width}")
    env = make(task)
    act_dim = env.action_space.shape[0]
    out = []
    for k in range(episodes):
        c = None if constant is None else (constant if k % 2 == 0 else -constant)
        policy = UniformPolicy(act_dim, seed + k, c, width)
        out.append(run_episode(env, policy, seed + k,
                               max_steps=get_spec(task).episode_steps)[1])
    return out
