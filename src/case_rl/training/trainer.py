"""Algorithm 1: explore an episode with pi_theta + safety filter, add it to D, update.

Writes a run directory: ``config.json``, ``metrics.csv`` (one row per episode),
TensorBoard events, ``checkpoint/`` (atomic, for resume) and ``final_params.eqx``.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from case_rl.agents.base import NO_SAFETY
from case_rl.algos import build_agent
from case_rl.config import Config, ConfigError
from case_rl.data.replay import FIELDS, ReplayBuffer
from case_rl.envs import get_spec, make, wrap
from case_rl.envs.registry import user_task
from case_rl.errors import EnvError, RunFilesError, SafetyFilterError, TrainingDivergedError
from case_rl.training.logger import RunLogger
from case_rl.training.rundir import (
    RunDirectoryError,
    RunLock,
    check_run_path,
    clear_run,
    existing_run_files,
)

METRIC_COLUMNS = [
    "episode", "env_steps", "episode_return", "episode_cost", "episode_length",
    "violation_rate", "filter_rate", "lagrange_multiplier", "wall_time",
    "time_acting", "time_model", "time_updates",
    "filter_latency_ms", "model_nll", "model_nll_heldout", "value_loss", "safety_loss",
    "cost_return", "rss_mb",
]


def resident_mb() -> float:
    """This process's anonymous resident memory now (Linux ``RssAnon``: heap, buffers,
    arrays; not the shared libraries' file pages, which the kernel may drop and reload at
    will), nan elsewhere: it should stay flat once the buffer is full (docs/performance.md)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    return float("nan")


class UniformPolicy:
    """Uniform random actions in [-width, width] (or every component held at
    ``constant``): the reference a learner's return and violations are read against, and
    the seed episodes of ``train.random_steps``."""

    def __init__(self, act_dim: int, seed: int | list[int], constant: float | None = None,
                 width: float = 1.0):
        self.rng, self.act_dim, self.constant = np.random.default_rng(seed), act_dim, constant
        self.width = width

    def begin_episode(self) -> None:
        pass

    def act(self, obs, explore=True, use_filter=True):
        a = (self.rng.uniform(-self.width, self.width, self.act_dim) if self.constant is None
             else np.full(self.act_dim, self.constant))
        return a, a, NO_SAFETY


class SeedThenPolicy:
    """A seed episode under ``train.random_stop_rate``: the seed policy acts until the
    episode's violating states number more than ``budget`` (the stop rate x the episode
    cap), then ``agent`` acts for the rest of the episode. Why: where random actions break
    the constraint at once (cartpole's slider), waiting for the episode's end to stop
    seeding costs a whole uniform episode of violations."""

    def __init__(self, seed_policy, agent, budget: float):
        self.seed_policy, self.agent, self.budget = seed_policy, agent, budget
        self.violations, self.handed_over = 0.0, False

    def begin_episode(self) -> None:
        self.seed_policy.begin_episode()
        self.violations, self.handed_over = 0.0, False

    def observe_cost(self, cost: float) -> None:
        self.violations += float(not cost <= 0)  # a NaN cost counts as a violation
        if not self.handed_over and self.violations > self.budget:
            self.handed_over = True
            self.agent.begin_episode()  # its episode starts where it takes over
        observe = getattr(self.agent, "observe_cost", None)
        if self.handed_over and observe is not None:
            observe(cost)

    def act(self, obs, explore=True, use_filter=True):
        actor = self.agent if self.handed_over else self.seed_policy
        return actor.act(obs, explore=explore, use_filter=use_filter)


@dataclass
class EpisodeStats:
    episode_return: float
    episode_cost: float
    episode_length: int
    filter_rate: float
    time_acting: float
    filter_latency_ms: float  # median wall time of a triggered decision (nan if none)

    @property
    def violation_rate(self) -> float:
        return self.episode_cost / max(self.episode_length, 1)


def run_episode(env, agent, seed: int | None, explore: bool = True,
                use_filter: bool = True, max_steps: int | None = None, on_step=None,
                watch_costs: bool = False):
    """One episode, truncated after ``max_steps`` steps (an env that never ends cannot
    hang a run); returns (transitions for D, EpisodeStats). ``on_step(step, obs,
    proposed, applied, info_of_act, reward, env_info)`` is called after every step (the
    evaluation's telemetry, the diagnostic scripts). ``watch_costs`` (exploration) shows
    an agent that has ``observe_cost`` the cost I(s_t) of each state before it decides."""
    agent.begin_episode()
    obs, info = env.reset(seed=seed)
    obs_cost = info["cost"]
    observe = getattr(agent, "observe_cost", None) if watch_costs else None
    ep = {k: [] for k in FIELDS}
    ret = cost = triggered = 0.0
    latencies, t_start, done, steps = [], time.perf_counter(), False, 0
    while not done:
        if observe is not None:
            observe(obs_cost)
        t0 = time.perf_counter()
        action, proposed, result = agent.act(obs, explore=explore, use_filter=use_filter)
        dt = time.perf_counter() - t0
        if bool(result.triggered):
            triggered += 1
            latencies.append(dt)
        next_obs, reward, terminated, truncated, info = env.step(action)
        for k, v in zip(FIELDS, (obs, action, reward, info["cost"], obs_cost,
                                 float(terminated), next_obs, proposed)):
            ep[k].append(v)
        if on_step is not None:
            on_step(steps, obs, proposed, action, result, reward, info)
        ret, cost, steps = ret + reward, cost + info["cost"], steps + 1
        truncated = truncated or (max_steps is not None and steps >= max_steps)
        obs, obs_cost, done = next_obs, info["cost"], terminated or truncated
    stats = EpisodeStats(ret, cost, steps, triggered / steps, time.perf_counter() - t_start,
                         float(np.median(latencies) * 1e3) if latencies else float("nan"))
    return {k: np.asarray(v, np.float32) for k, v in ep.items()}, stats


def write_spaces(out_dir: Path, env, spec) -> None:
    """``spaces.json``: the sizes, the env's own action box and what the agent reads of the
    task spec, so that export needs neither the env nor its code (deploy's env units)."""
    import json

    from case_rl.envs.adapters import native_action_box

    low, high = native_action_box(env)
    (out_dir / "spaces.json").write_text(json.dumps({
        "obs_dim": int(env.observation_space.shape[0]),
        "act_dim": int(env.action_space.shape[0]),
        "env_action_low": low, "env_action_high": high,
        "spec": {"eps_safe": spec.eps_safe, "cost_limit": spec.cost_limit,
                 "episode_steps": spec.episode_steps,
                 "terminates": bool(spec.terminates)}}, indent=1))


class DeferredInterrupt:
    """The first Ctrl-C lets the running episode finish (its update and its metrics row)
    and then stops with a checkpoint, so a resumed run continues from a state an
    uninterrupted run also passes through; a second Ctrl-C stops at once and keeps the
    last periodic checkpoint. Only in the main thread (signal handlers live there)."""

    def __enter__(self):
        self.requested = self.forced = False
        self._old = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        self.requested = True
        # the second Ctrl-C takes the OS default: the process ends at once, even inside a
        # long compiled update (a Python handler would wait for it to return); checkpoints
        # are written atomically, so this loses only the episodes since the last one
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        print("\ncase-rl: stopping after this episode's update (Ctrl-C again to stop now, "
              "losing the episodes since the last checkpoint)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


class Trainer:
    def __init__(self, cfg: Config, out_dir: str | Path, show_progress: bool = True,
                 tensorboard: bool = True, wandb: bool = False, agent=None, env=None):
        """``cfg``: any algorithm's config (``case_rl.algos``); ``agent``: an object that
        satisfies ``agents/base.Agent`` for that config (default: built from it); ``env``:
        a user's Gymnasium env reporting ``info["cost"]`` (default: ``cfg.train.task``; a
        run on an env object resumes and evaluates in Python only; for the command line
        name its factory as ``--task package.module:make_env``)."""
        self.cfg = cfg.validate()
        if env is not None:
            self.spec = user_task(cfg.train.task, factory=lambda: env)
        else:
            self.spec = get_spec(cfg.train.task)
        if cfg.train.buffer_capacity < self.spec.episode_steps:
            raise ConfigError(f"train.buffer_capacity ({cfg.train.buffer_capacity}) is smaller "
                              f"than one episode of {cfg.train.task} ({self.spec.episode_steps} "
                              "steps)")
        self.out_dir = check_run_path(Path(out_dir))
        self.env = wrap(env) if env is not None else make(cfg.train.task)
        obs_dim = self.env.observation_space.shape[0]
        act_space = self.env.action_space
        if not (np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0)):
            raise EnvError(f"task {cfg.train.task!r} has action box [{act_space.low}, "
                             f"{act_space.high}]; case-rl needs a [-1, 1] box (rescale the env)")
        act_dim = self.act_dim = act_space.shape[0]
        self.agent = agent if agent is not None else build_agent(cfg, obs_dim, act_dim,
                                                                 self.spec)
        self.buffer = ReplayBuffer(cfg.train.buffer_capacity, obs_dim, act_dim,
                                   self.agent.buffer_members,
                                   np.random.default_rng(cfg.train.seed))
        self.episode, self.env_steps, self.wall_time = 0, 0, 0.0
        self.seeding_stopped = False  # train.random_stop_rate ended the seed episodes
        self.show_progress = show_progress
        self.tensorboard, self.wandb = tensorboard, wandb

    def episode_seed(self) -> int:
        # every episode's initial state is a function of (seed, episode): resumable
        return int(np.random.SeedSequence([self.cfg.train.seed, self.episode]).generate_state(1)[0])

    def train(self, resume: bool = False, overwrite: bool = False) -> Path:
        """Run Algorithm 1 to ``train.total_steps``; the run directory is locked for the
        whole run. ``resume`` continues from its checkpoint; a fresh run refuses a
        directory that already holds run files unless ``overwrite``."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with RunLock(self.out_dir):
            return self._train(resume, overwrite)

    def _train(self, resume: bool, overwrite: bool) -> Path:
        from case_rl.training import checkpoint

        if resume:
            if not checkpoint.maybe_resume(self):
                raise RunFilesError(f"{self.out_dir}: no checkpoint to resume from")
        elif existing_run_files(self.out_dir):
            if not overwrite:
                found = ", ".join(existing_run_files(self.out_dir))
                hint = (f"continue it with 'case-rl train --resume {self.out_dir}', "
                        if checkpoint.find(self.out_dir) is not None else "")
                raise RunDirectoryError(
                    f"{self.out_dir} already holds a run ({found}); {hint}choose a new --out, "
                    "or pass --overwrite to replace it")
            clear_run(self.out_dir)
        write_spaces(self.out_dir, self.env, self.spec)
        logger = RunLogger(self.out_dir, self.columns, self.cfg, self.tensorboard,
                           resume_rows=self.episode, wandb=self.wandb,
                           resume_step=self.env_steps if resume else None)
        progress = logger.progress(self.cfg.train.total_steps, self.env_steps,
                                   self.show_progress)
        guard = DeferredInterrupt()
        try:
            with progress, guard:
                while self.env_steps < self.cfg.train.total_steps:
                    row = self.train_episode()
                    logger.write(row)
                    progress.advance(row)
                    if self.episode % self.cfg.train.checkpoint_every == 0:
                        checkpoint.save(self)
                    if guard.requested and self.env_steps < self.cfg.train.total_steps:
                        raise KeyboardInterrupt  # (a run that just finished finishes)
        except KeyboardInterrupt:
            if not guard.forced:  # at an episode boundary: a state a full run also has
                checkpoint.save(self)
            logger.close()
            raise
        except TrainingDivergedError as e:
            # nothing of the diverged update is written: the last checkpoint stays as it was
            logger.close()
            raise TrainingDivergedError(
                f"training diverged in the update after episode {self.episode}: {e}; "
                f"{self._where_now()}") from None
        except SafetyFilterError as e:
            logger.close()  # the episode stopped before the uncertified action was applied
            raise SafetyFilterError(f"in exploration episode {self.episode + 1}: {e}; "
                                    f"{self._where_now()}", e.policy_action,
                                    e.worst_value) from None
        checkpoint.save(self)
        checkpoint.save_final_params(self.agent, self.out_dir / "final_params.eqx")
        logger.close()
        return self.out_dir

    def _where_now(self) -> str:
        from case_rl.training import checkpoint

        last = checkpoint.find(self.out_dir)
        where = f"last good checkpoint: {last}" if last else "no checkpoint was written yet"
        # --resume keeps the run's own config, so other settings mean a new run
        return (f"{where}; to try other settings start a new run (a new --out, or "
                "--overwrite); 'case-rl train --resume' continues with the same config")

    def train_episode(self) -> dict:
        t0 = time.perf_counter()
        use_filter = self.agent.safety_active(self.episode)
        cap = self.cfg.train.max_episode_steps or self.spec.episode_steps
        # seed episodes (train.random_steps): uniform actions, so that a learned model's
        # first data spans the action box, not only the young policy's small actions
        seeding = (not self.seeding_stopped and self.cfg.train.seeding(
            self.env_steps, self.episode, self.spec.episode_steps))
        stop = self.cfg.train.random_stop_rate
        actor = self.agent
        if seeding:
            actor = UniformPolicy(self.act_dim, [self.episode_seed(), 1],
                                  width=self.cfg.train.random_action_range)
            if stop is not None:  # the policy takes over once the budget is spent
                actor = SeedThenPolicy(actor, self.agent, stop * cap)
        transitions, stats = run_episode(self.env, actor, self.episode_seed(),
                                         use_filter=use_filter, max_steps=cap,
                                         watch_costs=True)
        self.buffer.add_episode(transitions)
        if seeding and stop is not None and (stats.violation_rate > stop
                                             or actor.handed_over):
            self.seeding_stopped = True
        self.episode += 1
        self.env_steps += stats.episode_length
        lam = self.agent.lagrange_multiplier()
        upd = {"time_model": 0.0, "time_updates": 0.0,
               "lagrange_multiplier": "" if lam is None else lam}  # empty: no multiplier
        if self.episode >= max(self.cfg.train.warmup_episodes, 1):
            upd.update(self.agent.update(self.buffer, fresh=transitions))
        self.wall_time += time.perf_counter() - t0
        row = {
            "episode": self.episode, "env_steps": self.env_steps,
            "episode_return": stats.episode_return, "episode_cost": stats.episode_cost,
            "episode_length": stats.episode_length, "violation_rate": stats.violation_rate,
            "filter_rate": stats.filter_rate, "wall_time": self.wall_time,
            "time_acting": stats.time_acting, "filter_latency_ms": stats.filter_latency_ms,
            "rss_mb": resident_mb(),
        }
        for k in self.columns:
            if k not in row:
                row[k] = upd.get(k, float("nan"))
        # the agent's other metrics reach TensorBoard / W&B, not the CSV
        row.update({k: v for k, v in upd.items() if k not in row})
        return row

    @property
    def columns(self) -> list[str]:
        """metrics.csv's columns: the shared ones (every method, comparable), then the
        agent's own ``metric_columns``."""
        own = getattr(self.agent, "metric_columns", ())
        return METRIC_COLUMNS + [c for c in own if c not in METRIC_COLUMNS]
