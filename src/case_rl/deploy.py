"""Run an exported CASE policy + safety filter with JAX alone.

    policy = case_rl.deploy.load("policy.zip")
    action, info = policy.act(obs)      # info["intervened"]: the filter replaced a_t

This module imports only the standard library, NumPy and JAX (no training code, no
environment library), so it is what goes onto the robot. The artifact is written by
``case-rl export``.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from case_rl.errors import CaseRLError, InputError, RunFilesError

FORMAT = "case-rl-policy-v1"


class DeployError(CaseRLError, RuntimeError):
    """An artifact that cannot be used, or a decision that must not reach a robot."""


class DeployedPolicy:
    """``act(obs)`` runs pi_theta's mean action, the eq. (4) trigger and, when triggered,
    the eq. (5) plan; one compiled call per decision."""

    def __init__(self, meta: dict, act_blob: bytes, policy_blob: bytes):
        from jax import export

        self.meta = meta
        self.obs_dim, self.act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        self._act = export.deserialize(bytearray(act_blob))
        self._policy = export.deserialize(bytearray(policy_blob))

    def act(self, obs, use_filter: bool = True):
        obs = np.asarray(obs, np.float32)
        if obs.shape != (self.obs_dim,):
            raise InputError(f"observation shape {obs.shape} != ({self.obs_dim},) expected by "
                             f"this policy (task {self.meta['task']!r})")
        if not np.all(np.isfinite(obs)):
            raise InputError(f"observation has NaN/inf entries: {obs}")
        fn = self._act if use_filter else self._policy
        action, policy_action, triggered, worst = fn.call(obs)
        if not np.all(np.isfinite(action)):
            # never hand a robot NaN: parameters that export accepted cannot produce one
            # from a finite state unless they were altered or the network overflowed
            raise DeployError(f"the policy returned a non-finite action {np.asarray(action)} "
                              f"for a finite observation; its parameters have diverged or "
                              f"overflow float32 at this state; do not use this artifact")
        info = {"intervened": bool(triggered), "policy_action": np.asarray(policy_action),
                "worst_safety_value": float(worst)}
        return np.asarray(action), info


def load(path: str | Path) -> DeployedPolicy:
    path = Path(path)
    if not path.exists():
        raise RunFilesError(f"{path}: no such artifact (write one with 'case-rl export')")
    try:
        with zipfile.ZipFile(path) as z:
            meta_bytes = z.read("meta.json")
            names = set(z.namelist())
            meta_digest = z.read("meta.json.sha256").decode() \
                if "meta.json.sha256" in names else None
            meta = json.loads(meta_bytes)
            blobs = {k: z.read(k) for k in meta.get("sha256", {}) if k in names}
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError,
            AttributeError) as e:
        raise DeployError(f"{path}: not a case-rl policy artifact ({e})") from None
    if meta_digest is None:
        raise DeployError(f"{path}: no meta.json.sha256; written by an older case-rl or not "
                          "by 'case-rl export': export it again")
    if hashlib.sha256(meta_bytes).hexdigest() != meta_digest.strip():
        raise DeployError(f"{path}: meta.json does not match its checksum (edited or "
                          "damaged); export the run again")
    missing = [k for k in ("obs_dim", "act_dim", "task", "sha256") if k not in meta]
    if missing or not isinstance(meta.get("sha256"), dict):
        raise DeployError(f"{path}: meta.json lacks {missing or ['sha256']}")
    absent = [k for k in meta["sha256"] if k not in blobs]
    if absent or not {"act.jaxexport", "act_policy.jaxexport"} <= set(blobs):
        raise DeployError(f"{path}: members {absent or 'act*.jaxexport'} are missing")
    if meta.get("format") != FORMAT:
        raise DeployError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    for name, digest in meta["sha256"].items():
        if hashlib.sha256(blobs[name]).hexdigest() != digest:
            raise DeployError(f"{path}: member {name} does not match its checksum (damaged)")
    return DeployedPolicy(meta, blobs["act.jaxexport"], blobs["act_policy.jaxexport"])
