"""``case-rl export DIR OUT``: the trained policy + trigger + filter as one artifact.

The artifact is a zip file holding
- ``act.jaxexport``: the jitted decision (policy mean action, eq. (4) trigger, eq. (5)
  plan when triggered) serialised with ``jax.export`` for CPU and CUDA, the learned
  policy, model ensemble, normaliser and safety-critic ensemble baked in as constants;
- ``act_policy.jaxexport``: the policy alone (the filter off);
- ``params.eqx``: the same parameters as Equinox leaves, for research use;
- ``meta.json``: algorithm, task, sizes, action box, eps_safe, the config, the format,
  the members' SHA-256; ``meta.json.sha256``: its own.

``case_rl.deploy.load`` reads it with JAX alone: no training code and no env library.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp

from case_rl.core.checks import all_finite
from case_rl.errors import InputError, TrainingDivergedError
from case_rl.experiments.evaluate import load_agent

FORMAT = "case-rl-policy-v1"
PLATFORMS = ("cpu", "cuda")


def exported_act(agent, use_filter: bool) -> bytes:
    """The agent's deterministic decision (``Agent.decision``), parameters baked in."""
    spec = jax.ShapeDtypeStruct((agent.obs_dim,), jnp.float32)
    return jax.export.export(jax.jit(agent.decision(use_filter)),
                             platforms=PLATFORMS)(spec).serialize()


def env_action_box(run_dir: Path) -> dict:
    """The env's own action bounds from the run's ``spaces.json`` (``{}`` for a run
    written before it existed): deploy maps actions into them."""
    path = run_dir / "spaces.json"
    if not path.exists():
        return {}
    rec = json.loads(path.read_text())
    return {"env_action_low": rec["env_action_low"], "env_action_high": rec["env_action_high"]}


def export_agent(run_dir: str | Path, out: str | Path, overrides: list[str] | None = None) -> Path:
    out = Path(out)
    if out.is_dir():
        raise InputError(f"{out} is a directory; give the artifact's file path, e.g. "
                         f"{out / 'policy.zip'}")
    agent, cfg = load_agent(run_dir, overrides, need_env=False)
    if not bool(all_finite(eqx.filter(agent.params, eqx.is_array))):
        raise TrainingDivergedError(f"{run_dir}: the parameters hold NaN/inf (the training "
                                    "diverged); nothing exported")
    blobs = {
        "act.jaxexport": exported_act(agent, True),
        "act_policy.jaxexport": exported_act(agent, False),
    }
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, agent.params)
    blobs["params.eqx"] = buf.getvalue()
    meta = {
        "format": FORMAT, "task": cfg.train.task, "run_dir": str(run_dir),
        "obs_dim": agent.obs_dim, "act_dim": agent.act_dim, "action_low": -1.0,
        "action_high": 1.0, **env_action_box(Path(run_dir)),
        "algo": cfg.ALGO, "eps_safe": getattr(agent, "eps_safe", None),
        "config": cfg.to_dict(),
        "platforms": list(PLATFORMS), "jax_version": jax.__version__,
        "sha256": {k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            meta_bytes = json.dumps(meta, indent=1).encode()
            z.writestr("meta.json", meta_bytes)
            # meta.json's own checksum: an edited meta.json is refused, not half-read
            z.writestr("meta.json.sha256", hashlib.sha256(meta_bytes).hexdigest())
            for name, blob in blobs.items():
                z.writestr(name, blob)
        os.replace(tmp, out)  # atomic: a killed export never leaves a half artifact at OUT
    finally:
        tmp.unlink(missing_ok=True)
    return out
