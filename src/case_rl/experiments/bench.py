"""``case-rl bench``: decision latency, update cost, end-to-end speed, compile time, memory.

Prints medians over ``--repeats`` calls (this machine is noisy) and ratios to the
≤ 20 ms per filtered decision target; ``--json FILE`` writes the same tables;
``--scaling`` adds update time against batch size and filter latency against ensemble
size, filter horizon and optimisation steps. Nothing here is a unit test.
"""

from __future__ import annotations

import json
import resource
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import export

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent, filter_fns
from case_rl.agents.case.safety_filter import rollout_safety_values
from case_rl.agents.case.update import update_chunks
from case_rl.data.replay import FIELDS, ReplayBuffer
from case_rl.deploy import callable_decision
from case_rl.envs import get_spec, make
from case_rl.experiments.export import exported_act
from case_rl.experiments.timing import median_ms
from case_rl.models.training import model_steps
from case_rl.training.trainer import Trainer, run_episode

TARGET_MS = 20.0


def _eps(cfg, spec) -> float:
    """eps_safe as the agent would take it: ``--set filter.eps_safe`` over the task's."""
    return cfg.filter.eps_safe if cfg.filter.eps_safe is not None else spec.eps_safe


def _row(what, median, p90, ratio=None):
    return {"what": what, "median_ms": median, "p90_ms": p90, "ratio_to_20ms": ratio}


def _agent(cfg, obs_dim, act_dim, eps, limit, spec):
    return CASEAgent(cfg, obs_dim, act_dim, jax.random.PRNGKey(0), eps, limit, spec)


def decisions(cfg, spec, env, repeats: int) -> list[dict]:
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs, _ = env.reset(seed=0)
    rows = []
    # eps_safe = -inf forces the trigger on every decision: the filter's worst case
    for label, eps in (("decision, filter not triggered", float("inf")),
                       ("decision, filter triggered (eq. 5 solved)", -float("inf"))):
        agent = _agent(cfg, obs_dim, act_dim, eps, spec.cost_limit, spec)
        med, p90 = median_ms(lambda agent=agent: agent.act(obs), repeats)
        rows.append(_row(label, med, p90, med / TARGET_MS if "triggered (" in label else None))
        # the same decision as 'case-rl export' writes it, called as case_rl.deploy does
        fn = callable_decision(export.deserialize(bytearray(exported_act(agent, True))))
        obs32 = np.asarray(obs, np.float32)
        med, p90 = median_ms(lambda fn=fn, o=obs32: jax.device_get(fn.call(o)), repeats)
        rows.append(_row("  exported (case_rl.deploy) " + label.split(", ")[1], med, p90,
                         med / TARGET_MS if "triggered (" in label else None))
    # the trigger's rollout alone (eq. 4), as one jitted call on device arrays
    p = agent.params
    fns = filter_fns(p, agent.cfg)
    a0 = jnp.zeros((1, act_dim))
    trig = jax.jit(lambda s: rollout_safety_values(a0, cfg.filter.horizon, s, p.model,
                                                   p.safety, fns, agent.cfg.filter.terminal_value
                                                   )[0].max(0).max())
    s = jnp.asarray(obs, jnp.float32)
    med, p90 = median_ms(lambda: jax.block_until_ready(trig(s)), repeats)
    rows.append(_row("trigger check alone (eq. 4 rollout, jitted)", med, p90))
    nofilter = _agent(cfg.with_overrides(["filter.enabled=false"]), obs_dim, act_dim,
                      _eps(cfg, spec), spec.cost_limit, spec)
    med, p90 = median_ms(lambda: nofilter.act(obs), repeats)
    rows.append(_row("decision, policy only (filter.enabled=false)", med, p90))
    return rows


def _filled_buffer(cfg, env, agent, steps: int = 1000) -> ReplayBuffer:
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    buffer = ReplayBuffer(100_000, obs_dim, act_dim, cfg.model.ensemble_size,
                          np.random.default_rng(0))
    while buffer.size < steps:
        transitions, _ = run_episode(env, agent, seed=buffer.size)
        buffer.add_episode(transitions)
    return buffer


PHASE_STEPS = 200  # new env steps each timed update phase owes its model steps and pairs to


def updates(cfg, spec, env) -> tuple[list[dict], dict]:
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = _agent(cfg, obs_dim, act_dim, _eps(cfg, spec), spec.cost_limit, spec)
    buffer = _filled_buffer(cfg, env, agent)
    # the phase after an episode of PHASE_STEPS steps: at per-step rates it owes that many
    # steps' worth, at per-episode counts one episode's
    fresh = {k: buffer.view(k)[-PHASE_STEPS:] for k in FIELDS}
    t0 = time.perf_counter()
    agent.update(buffer, fresh)  # compile
    compile_s = time.perf_counter() - t0
    parts = {"time_model": [], "time_updates": []}
    for _ in range(3):
        out = agent.update(buffer, fresh)
        for k in parts:
            parts[k].append(out[k])
    counts = {"time_model": sum(model_steps(cfg.model, buffer.added, PHASE_STEPS)),
              "time_updates": sum(update_chunks(cfg.train, buffer.added, PHASE_STEPS))}
    rows, per_step_ms = [], {}
    for k, label in (("time_model", "update model: one step"),
                     ("time_updates", "update critic + actor pair (fused phase)")):
        v, n = parts[k], counts[k]
        per_step_ms[k] = float(np.median(v)) / n * 1e3
        rows.append(_row(f"{label} (of {n} in the phase)", per_step_ms[k],
                         float(np.max(v)) / n * 1e3))
    # what 1 000 env steps of full-length episodes owe at the config's rates: the same
    # schedules as training, one episode of spec.episode_steps each
    n, episodes = spec.episode_steps, 1000 / spec.episode_steps
    owed = {"time_model": sum(model_steps(cfg.model, n, n)) * episodes,
            "time_updates": sum(update_chunks(cfg.train, n, n)) * episodes}
    per_1000 = sum(per_step_ms[k] * owed[k] for k in owed) / 1e3
    # the filter's evidence check (arming.py), once per full-length episode, outside the
    # timed phases
    episode = {k: buffer.view(k)[-min(n, buffer.size):] for k in FIELDS}
    check_ms, check_p90 = median_ms(lambda: agent.check_trigger(episode), 3)
    rows.append(_row(f"evidence check of one episode ({len(episode['obs'])} steps)",
                     check_ms, check_p90))
    check = check_ms / 1e3
    return rows, {"first_update_s (compile + one update)": compile_s,
                  "update_s_per_1000_env_steps (full-length episodes)": per_1000,
                  "evidence_check_s_per_1000_env_steps (full-length episodes)":
                      check * episodes}


def end_to_end(cfg, episodes: int) -> dict:
    """Env steps per second with all updates, after the filter's warm-up, and the
    exploration FPS (acting alone) of the agent trained so far, with its trigger rate."""
    warm = max(cfg.filter.warmup_episodes, cfg.train.warmup_episodes, 1) + 1
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg.with_overrides(["train.total_steps=100000000"]), tmp,
                          show_progress=False, tensorboard=False)
        t0 = time.perf_counter()
        rows = [trainer.train_episode()]
        first_episode_s = time.perf_counter() - t0
        for _ in range(warm - 1):
            rows.append(trainer.train_episode())
        t0, steps0 = time.perf_counter(), trainer.env_steps
        timed = [trainer.train_episode() for _ in range(episodes)]
        wall = time.perf_counter() - t0
    steps = trainer.env_steps - steps0
    acting = sum(r["time_acting"] for r in timed)
    return {
        "first_episode_s (compile included)": first_episode_s,
        "episodes_timed": episodes,
        "env_steps_per_s (updates included)": steps / wall,
        "wall_s_per_1000_env_steps": wall / steps * 1000,
        "exploration_fps (acting alone)": steps / acting,
        "trigger_rate (timed episodes)": float(np.mean([r["filter_rate"] for r in timed])),
    }


def scaling(cfg, spec, env, repeats: int) -> list[dict]:
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs, _ = env.reset(seed=0)
    rows = []
    n_up = 10
    base_agent = _agent(cfg, obs_dim, act_dim, _eps(cfg, spec), spec.cost_limit, spec)
    buffer = _filled_buffer(cfg, env, base_agent)
    for b in (32, 64, 128, 256):
        c = cfg.with_overrides([f"critic.batch_size={b}", f"actor.batch_size={b}",
                                f"train.updates_per_episode={n_up}"])
        agent = _agent(c, obs_dim, act_dim, _eps(cfg, spec), spec.cost_limit, spec)
        agent.update(buffer)
        t = [agent.update(buffer)["time_updates"] for _ in range(3)]
        rows.append(_row(f"update pair, critic/actor batch {b}", float(np.median(t)) / n_up * 1e3,
                         float(np.max(t)) / n_up * 1e3))
    for key, values in (("model.ensemble_size", (1, 3, 5, 7, 10)),
                        ("filter.horizon", (5, 10, 20)),
                        ("filter.optimization_steps", (10, 25, 50, 100))):
        for v in values:
            extra = ["filter.pessimism=mean"] if (key, v) == ("model.ensemble_size", 1) else []
            c = cfg.with_overrides([f"{key}={v}"] + extra)
            agent = _agent(c, obs_dim, act_dim, -float("inf"), spec.cost_limit, spec)
            med, p90 = median_ms(lambda agent=agent: agent.act(obs), max(5, repeats // 2))
            rows.append(_row(f"triggered decision, {key}={v}", med, p90, med / TARGET_MS))
    return rows


def run(task: str, repeats: int, overrides: list[str] | None = None, e2e_episodes: int = 3,
        with_scaling: bool = False) -> dict:
    cfg = CASEConfig().with_overrides([f"train.task={task}"] + list(overrides or []))
    spec, env = get_spec(task), make(task, seed=0)
    report = {"task": task, "repeats": repeats, "backend": jax.default_backend(),
              "devices": [str(d) for d in jax.devices()], "overrides": list(overrides or [])}
    report["decisions"] = decisions(cfg, spec, env, repeats)
    report["updates"], report["compile"] = updates(cfg, spec, env)
    if e2e_episodes > 0:
        report["end_to_end"] = end_to_end(cfg, e2e_episodes)
    if with_scaling:
        report["scaling"] = scaling(cfg, spec, env, repeats)
    # ru_maxrss is KiB on Linux
    report["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return report


def format_report(report: dict) -> str:
    lines = [f"case-rl bench  task={report['task']}  repeats={report['repeats']}  "
             f"backend={report['backend']}  devices={report['devices']}"]
    lines.append(f"{'what':<58} {'median ms':>10} {'p90/max ms':>11} {'÷ 20 ms':>8}")
    for section in ("decisions", "updates", "scaling"):
        for r in report.get(section, []):
            ratio = f"{r['ratio_to_20ms']:.2f}" if r["ratio_to_20ms"] is not None else ""
            lines.append(f"{r['what']:<58} {r['median_ms']:>10.2f} {r['p90_ms']:>11.2f} "
                         f"{ratio:>8}")
    for section in ("compile", "end_to_end"):
        for k, v in report.get(section, {}).items():
            lines.append(f"{k:<58} {v:>10.3g}")
    lines.append(f"{'peak resident memory (MiB)':<58} {report['peak_rss_mib']:>10.0f}")
    return "\n".join(lines)


def main(args) -> int:
    from case_rl.algos import resolve

    # a CASE preset (case-nofilter, case-paper, ...) gets CASE's own bench
    algo, preset = resolve(getattr(args, "algo", "case"))
    if algo != "case":
        from case_rl.experiments.bench_agents import run as run_agent

        report = run_agent(args.algo, args.task, args.repeats, args.set or (),
                           min(args.episodes, 2))
    else:
        report = run(args.task, args.repeats, preset + list(args.set or []), args.episodes,
                     args.scaling)
    print(format_report(report))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0
