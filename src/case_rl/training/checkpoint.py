"""Atomic checkpoints and resume.

A checkpoint is a directory ``checkpoint/`` with ``agent.eqx`` (all parameters and
optimiser states), ``buffer.npz`` (the replay buffer with its bootstrap weights),
``state.json`` (episode, env steps, wall time, PRNG states), ``metrics.csv`` (the rows
written so far) and ``manifest.json`` (SHA-256 of each file). It is written to
``checkpoint.tmp/`` and swapped in with renames, so a killed write leaves the previous good
checkpoint loadable; the one before is kept as ``checkpoint.old`` and resume falls back to
it when ``checkpoint/`` is damaged.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from case_rl.errors import CaseRLError

FORMAT = "case-rl-checkpoint-v1"


class CheckpointError(CaseRLError, RuntimeError):
    pass


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save(trainer) -> Path:
    out = trainer.out_dir
    tmp, final, old = out / "checkpoint.tmp", out / "checkpoint", out / "checkpoint.old"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    agent = trainer.agent
    eqx.tree_serialise_leaves(tmp / "agent.eqx", (agent.params, agent.opt_states))
    np.savez(tmp / "buffer.npz", **trainer.buffer.state_dict())
    state = {
        "format": FORMAT, "task": trainer.cfg.train.task, "config": trainer.cfg.to_dict(),
        "episode": trainer.episode, "env_steps": trainer.env_steps,
        "wall_time": trainer.wall_time, "seeding_stopped": trainer.seeding_stopped,
        "agent_key": np.asarray(jax.random.key_data(agent.key)).tolist()
        if jnp.issubdtype(agent.key.dtype, jax.dtypes.prng_key) else np.asarray(agent.key).tolist(),
        "buffer_rng": trainer.buffer.rng.bit_generator.state,
        # an agent's host-side state beyond its arrays (optional: agents/base.py)
        "agent_state": agent.checkpoint_state() if hasattr(agent, "checkpoint_state") else {},
    }
    (tmp / "state.json").write_text(json.dumps(state))
    names = ["agent.eqx", "buffer.npz", "state.json"]
    if (out / "metrics.csv").exists():  # the metrics written so far travel with the state
        shutil.copyfile(out / "metrics.csv", tmp / "metrics.csv")
        names.append("metrics.csv")
    manifest = {name: _sha256(tmp / name) for name in names}
    (tmp / "manifest.json").write_text(json.dumps(manifest))
    for f in tmp.iterdir():
        with f.open("rb") as fh:
            os.fsync(fh.fileno())
    if final.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(tmp, final)
    # the previous checkpoint stays as checkpoint.old, the fallback when this one turns out
    # damaged later (disk errors); a checkpoint that does not read back is an error now
    validate(final)
    return final


def validate(ckpt: Path) -> dict:
    manifest_path = ckpt / "manifest.json"
    if not manifest_path.exists():
        raise CheckpointError(f"{manifest_path}: missing; {ckpt} is not a case-rl checkpoint")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{manifest_path}: not valid JSON ({e})") from None
    known = {"agent.eqx", "buffer.npz", "state.json", "metrics.csv"}
    if not (isinstance(manifest, dict) and {"agent.eqx", "buffer.npz", "state.json"}
            <= set(manifest) <= known and all(isinstance(v, str) for v in manifest.values())):
        raise CheckpointError(f"{manifest_path}: not a checkpoint manifest (a mapping of "
                              f"{sorted(known)} to SHA-256 digests); the checkpoint is damaged")
    for name, digest in manifest.items():
        f = ckpt / name
        if not f.exists():
            raise CheckpointError(f"{f}: missing from the checkpoint")
        if _sha256(f) != digest:
            raise CheckpointError(f"{f}: content does not match its checksum (truncated or "
                                  "damaged)")
    state = json.loads((ckpt / "state.json").read_text())
    if state.get("format") != FORMAT:
        raise CheckpointError(f"{ckpt / 'state.json'}: format {state.get('format')!r}, "
                              f"expected {FORMAT!r}")
    return state


def find(out_dir: Path) -> Path | None:
    for name in ("checkpoint", "checkpoint.old"):
        if (out_dir / name / "manifest.json").exists():
            return out_dir / name
    return None


def newest_valid(out_dir: Path, warn=None) -> tuple[Path, dict] | None:
    """(checkpoint, its state) of the newest checkpoint that validates: ``checkpoint/``,
    else ``checkpoint.old`` (``warn`` is told why); None when there is none; the first
    error when neither validates."""
    found = [out_dir / n for n in ("checkpoint", "checkpoint.old")
             if (out_dir / n / "manifest.json").exists()]
    errors = []
    for ckpt in found:
        try:
            state = validate(ckpt)
        except (CheckpointError, OSError, ValueError) as e:
            errors.append(e)
            continue
        if errors and warn is not None:
            warn(f"case-rl: {errors[0]}; resuming from the previous checkpoint {ckpt}")
        return ckpt, state
    if errors:
        raise errors[0]
    return None


def maybe_resume(trainer, may_differ: frozenset[str] = frozenset()) -> bool:
    """Resume ``trainer`` from its newest valid checkpoint; False when there is none.
    ``may_differ``: dotted config keys allowed to differ from the saved run's (a
    diagnostic that changes a setting for what follows, scripts/trace_filter_episode.py);
    any other difference is refused."""
    import sys

    found = newest_valid(trainer.out_dir, warn=lambda m: print(m, file=sys.stderr))
    if found is None:
        return False
    ckpt, state = found
    saved = dict(state["config"])
    saved_algo = saved.get("algo", "case")  # checkpoints from before algorithms were named
    if saved_algo != trainer.cfg.ALGO:
        raise CheckpointError(f"{ckpt}: written by algorithm {saved_algo!r}, not "
                              f"{trainer.cfg.ALGO!r}; resume with the run's own config")
    # total_steps may grow on resume (to extend a run); everything else must match
    diff = [k for k in trainer.cfg.differences(saved) if k not in may_differ]
    if diff:
        raise CheckpointError(f"{ckpt}: saved with a different config (keys {diff}); resume "
                              "with the run's own config or use a new --out directory")
    agent = trainer.agent
    try:
        agent.params, agent.opt_states = eqx.tree_deserialise_leaves(
            ckpt / "agent.eqx", (agent.params, agent.opt_states))
    except Exception as e:  # wrong shapes or a foreign file
        raise CheckpointError(f"{ckpt / 'agent.eqx'}: cannot be loaded into this agent ({e})") \
            from None
    key = np.asarray(state["agent_key"], np.uint32)
    agent.key = jax.random.wrap_key_data(key) if jnp.issubdtype(
        agent.key.dtype, jax.dtypes.prng_key) else jnp.asarray(key)
    if hasattr(agent, "restore_checkpoint_state"):
        agent.restore_checkpoint_state(state.get("agent_state", {}))
    with np.load(ckpt / "buffer.npz") as data:
        trainer.buffer.load_state_dict({k: data[k] for k in data.files})
    trainer.buffer.rng.bit_generator.state = state["buffer_rng"]
    trainer.episode, trainer.env_steps = state["episode"], state["env_steps"]
    if (ckpt / "metrics.csv").exists():
        # the checkpoint's copy is authoritative: rows written after it are dropped, rows a
        # damaged metrics.csv lost are restored
        tmp = trainer.out_dir / "metrics.csv.tmp"
        shutil.copyfile(ckpt / "metrics.csv", tmp)
        os.replace(tmp, trainer.out_dir / "metrics.csv")
    trainer.wall_time = state["wall_time"]
    trainer.seeding_stopped = state.get("seeding_stopped", False)  # older checkpoints: none
    return True


def save_final_params(agent, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    eqx.tree_serialise_leaves(tmp, agent.params)
    os.replace(tmp, path)
