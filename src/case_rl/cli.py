"""case-rl: constrained model-based RL with a pessimistic safety filter (CASE) and its
baselines. Commands: train, sweep, eval, plot, plot-episode, report, export, bench,
algos, tasks; 'case-rl COMMAND --help' for each."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from case_rl.config import Config, ConfigError
from case_rl.errors import CaseRLError, InputError, MissingDependencyError, RunFilesError


def _build_config(args) -> Config:
    from case_rl.algos import default_config, resolve

    algo, overrides = resolve(args.algo)
    cfg = default_config(algo)
    preset = [f"train.preset={args.algo}"] if args.algo != algo else []
    overrides = overrides + preset + list(args.set or [])
    if args.task is not None:
        overrides.append(f"train.task={args.task}")
    if args.steps is not None:
        overrides.append(f"train.total_steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    return cfg.with_overrides(overrides)


def cmd_train(args) -> int:
    from case_rl.envs import get_spec
    from case_rl.training.trainer import Trainer

    if args.resume:
        ignored = [flag for flag, value in (("--task", args.task), ("--seed", args.seed),
                                           ("--out", args.out), ("--set", args.set),
                                           ("--algo", args.algo if args.algo != "case"
                                            else None))
                   if value is not None]
        if ignored:
            # a resumed run continues with the config it was started with
            raise ConfigError(f"--resume continues a run with its own config.json; it takes "
                              f"--steps (to extend it), --quiet and --wandb, not "
                              f"{', '.join(ignored)}")
        out = Path(args.resume)
        cfg_path = out / "config.json"
        if not cfg_path.exists():
            raise RunFilesError(f"{cfg_path}: missing; --resume needs a run directory")
        from case_rl.experiments.evaluate import read_config

        cfg = read_config(cfg_path)
        if args.overwrite:
            raise ConfigError("--overwrite replaces a run and --resume continues it: give one")
        if args.steps is not None:  # allow extending a finished run
            _check_steps(args.steps)
            done = _steps_done(out)
            if done is not None and args.steps < done:
                raise ConfigError(f"--steps {args.steps} is below the {done} env steps "
                                  f"{out} has already run; give a larger --steps to extend it")
            cfg = cfg.with_overrides([f"train.total_steps={args.steps}"])
    else:
        if args.steps is not None:
            _check_steps(args.steps)
        cfg = _build_config(args)
        get_spec(cfg.train.task)  # unknown task: error before anything is written
        task = cfg.train.task.replace(":", "-").replace("/", "-")  # a module:function task
        out = Path(args.out) if args.out else Path("runs") / (
            f"{args.algo}-{task}-s{cfg.train.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.wandb:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise MissingDependencyError("--wandb needs Weights & Biases: pip install wandb "
                                         "(it is not a dependency of case-rl)") from None
    trainer = Trainer(cfg, out, show_progress=not args.quiet, wandb=args.wandb)
    print(f"run directory: {out}", file=sys.stderr, flush=True)  # known from the start
    trainer.train(resume=bool(args.resume), overwrite=args.overwrite)
    print(f"run directory: {out}")
    return 0


def _check_steps(steps: int) -> None:
    if steps < 1:
        raise ConfigError(f"--steps must be >= 1 (environment steps), got {steps}")


def _steps_done(run_dir: Path) -> int | None:
    """The env steps of a run's checkpoint, None without one."""
    from case_rl.training.checkpoint import find

    ckpt = find(run_dir)
    try:
        return int(json.loads((ckpt / "state.json").read_text())["env_steps"]) if ckpt else None
    except (OSError, ValueError, KeyError, TypeError):
        return None  # a damaged checkpoint: resume says so


def cmd_algos(args) -> int:
    from case_rl.algos import ALGORITHMS, PRESETS

    print(f"{'algorithm':<14} {'what':<66} source")
    for a in ALGORITHMS.values():
        print(f"{a.name:<14} {a.summary:<66} {a.source}")
    print("\npresets (case-rl train --algo / sweep --algos):")
    for name, (algo, sets) in PRESETS.items():
        print(f"{name:<24} {algo} {' '.join('--set ' + x for x in sets)}")
    return 0


def cmd_tasks(args) -> int:
    import warnings

    from case_rl.envs import get_spec, make, task_names

    print(f"{'task':<30} {'suite':<18} {'obs':>4} {'act':>4} {'steps':>6}  constraint")
    for name in task_names():
        spec = get_spec(name)
        with warnings.catch_warnings():  # the envs' own deprecation notices, not ours
            warnings.simplefilter("ignore")
            env = make(name)
        print(f"{name:<30} {spec.suite:<18} {env.observation_space.shape[0]:>4} "
              f"{env.action_space.shape[0]:>4} {spec.episode_steps:>6}  {spec.constraint}")
    return 0


def cmd_bench(args) -> int:
    from case_rl.experiments.bench import main as bench_main

    return bench_main(args)


def cmd_eval(args) -> int:
    from case_rl.experiments.evaluate import evaluate, summary

    out = evaluate(args.run_dir, episodes=args.episodes, use_filter=not args.no_filter,
                   explore=args.explore, seed=args.seed, tag=args.tag, overrides=args.set)
    print(summary(out))
    return 0


def cmd_plot_episode(args) -> int:
    from case_rl.experiments.analysis import plot_episode

    out = args.out or str(Path(args.eval_dir) / f"episode-{args.episode}")
    for p in plot_episode(args.eval_dir, args.episode, out):
        print(p)
    return 0


def cmd_plot(args) -> int:
    from case_rl.experiments.analysis import plot_runs

    # default: in the runs' common directory (a single run's own), not the working directory
    dirs = [Path(d).resolve() for d in args.run_dirs]
    dirs = [d.parent if d.suffix == ".csv" else d for d in dirs]  # committed NAME.csv runs
    out = args.out or str(Path(os.path.commonpath([str(d) for d in dirs])) / "curves")
    for p in plot_runs(args.run_dirs, out, smooth_steps=args.smooth):
        print(p)
    return 0


def cmd_report(args) -> int:
    from case_rl.experiments.analysis import format_report, report_rows
    from case_rl.experiments.tables import block_table, episode_table

    if args.every is not None and not args.episodes:
        raise InputError("--every K applies to --episodes only")
    if args.episodes:
        print("\n\n".join(episode_table(r, args.every or 1) for r in args.run_dirs))
    elif args.blocks is not None or args.block_steps is not None:
        print(block_table(args.run_dirs, args.blocks, args.block_steps))
    else:
        print(format_report(report_rows(args.run_dirs)))
    return 0


def cmd_export(args) -> int:
    from case_rl.experiments.export import export_agent

    print(export_agent(args.run_dir, args.out, overrides=args.set))
    return 0


def cmd_sweep(args) -> int:
    try:
        import ray  # noqa: F401
    except ImportError:
        print("case-rl: error: sweeps need Ray: pip install 'case-rl[sweep]'", file=sys.stderr)
        return 2
    from case_rl.experiments.sweep import sweep

    results = sweep(args.algos, args.tasks, args.seeds, steps=args.steps, out=args.out,
                    address=args.address, cpus_per_run=args.cpus_per_run,
                    gpus_per_run=args.gpus_per_run, overrides=args.set or ())
    failed = [r for r in results if r[1].startswith("failed")]
    return 1 if failed else 0


def enable_compilation_cache() -> str | None:
    """JAX's persistent compilation cache for the command line, so that a second run of
    the same config starts warm (docs/performance.md: first episode cold vs warm).
    ``JAX_COMPILATION_CACHE_DIR`` wins when set; ``CASE_RL_CACHE_DIR=`` (empty) turns it
    off; the default is ``$XDG_CACHE_HOME/case-rl/jax`` (``~/.cache/case-rl/jax``)."""
    import os

    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if path is None:
        path = os.environ.get("CASE_RL_CACHE_DIR")
        if path is None:
            base = os.environ.get("XDG_CACHE_HOME") or os.path.join(
                os.path.expanduser("~"), ".cache")
            path = os.path.join(base, "case-rl", "jax")
    if not path:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    # programs that compile in under 0.5 s are cheaper to recompile than to look up
    if os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS") is None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="case-rl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    tr = sub.add_parser("train", help="train an algorithm (default CASE, Algorithm 1)")
    tr.add_argument("--algo", default="case",
                    help="algorithm or preset (see 'case-rl algos'); default case")
    tr.add_argument("--task", help="task name (see 'case-rl tasks'); default quad2d-stab")
    tr.add_argument("--steps", type=int, help="environment steps (train.total_steps; "
                    "default 6000, about 25 quad2d episodes)")
    tr.add_argument("--seed", type=int, help="random seed (train.seed)")
    tr.add_argument("--out", help="run directory (default runs/ALGO-TASK-sSEED-TIME)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override any config value, e.g. --set filter.enabled=false")
    tr.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its checkpoint")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.add_argument("--overwrite", action="store_true",
                    help="replace the run already in --out (default: refuse)")
    tr.add_argument("--wandb", action="store_true",
                    help="also log to Weights & Biases (needs 'pip install wandb')")
    tr.set_defaults(func=cmd_train)

    al = sub.add_parser("algos", help="list the algorithms and presets, with their sources")
    al.set_defaults(func=cmd_algos)

    ta = sub.add_parser("tasks", help="list the registered tasks")
    ta.set_defaults(func=cmd_tasks)

    be = sub.add_parser("bench", help="time the filter decision and the update parts")
    be.add_argument("--task", default="quad2d-stab")
    be.add_argument("--algo", default="case",
                    help="algorithm or preset (CASE's bench is the detailed one)")
    be.add_argument("--repeats", type=int, default=50)
    be.add_argument("--set", action="append", metavar="KEY=VALUE")
    be.add_argument("--json", metavar="FILE", help="also write the tables as JSON")
    be.add_argument("--episodes", type=int, default=3,
                    help="episodes timed end to end after the filter's warm-up (0: skip)")
    be.add_argument("--scaling", action="store_true",
                    help="update time vs batch size, filter latency vs ensemble size, "
                         "horizon and optimisation steps")
    be.set_defaults(func=cmd_bench)

    ev = sub.add_parser("eval", help="evaluation episodes of a saved agent, with telemetry")
    ev.add_argument("run_dir")
    ev.add_argument("--episodes", type=int, default=5)
    ev.add_argument("--no-filter", action="store_true", help="policy alone")
    ev.add_argument("--explore", action="store_true",
                    help="sample actions as during training (default: the policy's mean)")
    ev.add_argument("--seed", type=int, default=1_000_000,
                    help="initial state of episode k is drawn with seed + k")
    ev.add_argument("--tag", help="write to RUN_DIR/eval-TAG instead of RUN_DIR/eval")
    ev.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config value for evaluation, e.g. filter.eps_safe=1.0")
    ev.set_defaults(func=cmd_eval)

    pe = sub.add_parser("plot-episode", help="draw one evaluation episode's filter telemetry")
    pe.add_argument("eval_dir", help="RUN_DIR/eval (written by 'case-rl eval')")
    pe.add_argument("--episode", type=int, default=0)
    pe.add_argument("--out", help="figure path without suffix (PNG + PDF); default "
                    "EVAL_DIR/episode-N")
    pe.set_defaults(func=cmd_plot_episode)

    pl = sub.add_parser("plot", help="return, violation rate and cumulative violations vs "
                                     "steps, mean and 95%% CI")
    pl.add_argument("run_dirs", nargs="+", metavar="RUN",
                    help="run directories, or committed NAME.csv files with "
                    "NAME.config.json beside them")
    pl.add_argument("--out", help="figure path without suffix (PNG + PDF); default "
                    "DIR/curves, DIR the runs' common directory")
    pl.add_argument("--smooth", type=float, default=0.0, metavar="STEPS",
                    help="moving average of the per-episode curves over STEPS env steps")
    pl.set_defaults(func=cmd_plot)

    rp = sub.add_parser("report", help="table per task and method with 95%% CIs over seeds")
    rp.add_argument("run_dirs", nargs="+", metavar="RUN",
                    help="run directories, or committed NAME.csv files with "
                    "NAME.config.json beside them")
    how = rp.add_mutually_exclusive_group()
    how.add_argument("--episodes", action="store_true",
                     help="instead: a markdown table per run, one line per episode")
    rp.add_argument("--every", type=int, default=None, metavar="K",
                    help="with --episodes: every K-th episode (and the last)")
    how.add_argument("--blocks", type=int, metavar="N",
                     help="instead: a markdown line per run, its episodes in N blocks")
    how.add_argument("--block-steps", type=int, metavar="N",
                     help="instead: as --blocks, in blocks of N env steps")
    rp.set_defaults(func=cmd_report)

    ex = sub.add_parser("export", help="policy + model + safety critic + filter as one file")
    ex.add_argument("run_dir")
    ex.add_argument("out", help="artifact path, e.g. policy.zip (load: case_rl.deploy.load)")
    ex.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a filter value for deployment, e.g. filter.eps_safe=1.0")
    ex.set_defaults(func=cmd_export)

    sw = sub.add_parser("sweep", help="methods x tasks x seeds on Ray (resumable)")
    sw.add_argument("--algos", nargs="+", default=["case"],
                    help="algorithms and presets (see 'case-rl algos')")
    sw.add_argument("--tasks", nargs="+", default=["quad2d-stab"])
    sw.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    sw.add_argument("--steps", type=int, help="environment steps per run")
    sw.add_argument("--out", default="sweeps/default", help="OUT/{algo}/{task}/s{seed}")
    sw.add_argument("--address", help="an existing Ray cluster (default: a local Ray)")
    sw.add_argument("--cpus-per-run", type=float, default=1.0)
    sw.add_argument("--gpus-per-run", type=float, default=0.0)
    sw.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="config override applied to every run")
    sw.set_defaults(func=cmd_sweep)

    args = parser.parse_args(argv)
    enable_compilation_cache()
    try:
        return args.func(args)
    except CaseRLError as e:  # ours, on purpose: one line; anything else keeps its traceback
        print(f"case-rl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        where = getattr(args, "resume", None) or getattr(args, "out", None)
        hint = f"; continue with 'case-rl train --resume {where}'" \
            if args.command == "train" and where else ""
        print(f"case-rl: stopped by Ctrl-C{hint}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`case-rl report ... | head`): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no 2nd error at exit
        return 0
    except OSError as e:  # the machine, not case-rl: disk full, read-only, permissions
        what = f"{e.strerror or e} ({e.filename})" if e.filename else str(e)
        print(f"case-rl: error: {what}; a run's last checkpoint, if it has one, is intact "
              "and resumes once the cause is fixed", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
