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

FORMAT = "case-rl-policy-v1"


class DeployError(RuntimeError):
    pass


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
            raise ValueError(f"observation shape {obs.shape} != ({self.obs_dim},) expected by "
                             f"this policy (task {self.meta['task']!r})")
        if not np.all(np.isfinite(obs)):
            raise ValueError(f"observation has NaN/inf entries: {obs}")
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
        raise FileNotFoundError(f"{path}: no such artifact (write one with 'case-rl export')")
    try:
        with zipfile.ZipFile(path) as z:
            meta = json.loads(z.read("meta.json"))
            blobs = {k: z.read(k) for k in meta.get("sha256", {})}
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as e:
        raise DeployError(f"{path}: not a case-rl policy artifact ({e})") from None
    if meta.get("format") != FORMAT:
        raise DeployError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    for name, digest in meta["sha256"].items():
        if hashlib.sha256(blobs[name]).hexdigest() != digest:
            raise DeployError(f"{path}: member {name} does not match its checksum (damaged)")
    return DeployedPolicy(meta, blobs["act.jaxexport"], blobs["act_policy.jaxexport"])
