"""Run an exported CASE policy + safety filter with JAX alone.

    policy = case_rl.deploy.load("policy.zip")
    action, info = policy.act(obs)      # in [-1, 1]; info["env_action"]: in the env's units
                                        # info["intervened"]: the filter replaced a_t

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

from case_rl.errors import CaseRLError, RunFilesError, SafetyFilterError, filter_failure_message
from case_rl.validation import as_float32_observation

FORMAT = "case-rl-policy-v1"


class DeployError(CaseRLError, RuntimeError):
    """An artifact that cannot be used, or a decision that must not reach a robot."""


class DeployedPolicy:
    """``act(obs)`` runs pi_theta's mean action, the eq. (4) trigger and, when triggered,
    the eq. (5) plan; one compiled call per decision."""

    def __init__(self, meta: dict, act_blob: bytes, policy_blob: bytes):
        from jax import export

        self.meta = meta
        try:
            self.obs_dim, self.act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
            self.low = np.broadcast_to(np.asarray(meta["action_low"], np.float32),
                                       (self.act_dim,))
            self.high = np.broadcast_to(np.asarray(meta["action_high"], np.float32),
                                        (self.act_dim,))
            env_box = [meta.get("env_action_low"), meta.get("env_action_high")]
            self.env_low, self.env_high = (None, None) if None in env_box else (
                np.asarray(b, np.float64).reshape(self.act_dim) for b in env_box)
        except (KeyError, TypeError, ValueError) as e:
            raise DeployError(f"meta.json: obs_dim, act_dim, action_low, action_high (and "
                              f"env_action_low/high) must be numbers ({e}); export the run "
                              "again") from None
        try:
            self._act = callable_decision(export.deserialize(bytearray(act_blob)))
            self._policy = callable_decision(export.deserialize(bytearray(policy_blob)))
        except Exception as e:  # what jax.export raises on foreign bytes is not one class
            raise DeployError(f"the compiled decision cannot be read ({type(e).__name__}: "
                              f"{str(e)[:200]}); the artifact was altered or written by an "
                              "incompatible JAX: export the run again") from None

    def act(self, obs, use_filter: bool = True) -> tuple[np.ndarray, dict]:
        obs = as_float32_observation(obs, self.obs_dim, f" (task {self.meta['task']!r})")
        fn = self._act if use_filter else self._policy
        action, policy_action, triggered, worst = (np.asarray(x) for x in fn.call(obs))
        if use_filter and bool(triggered) and not np.all(np.isfinite(action)):
            # a non-finite safety value triggers and certifies nothing (fail closed)
            raise SafetyFilterError(filter_failure_message(obs, float(worst)),
                                    policy_action, float(worst))
        if not np.all(np.isfinite(action)):
            # never hand a robot NaN: parameters that export accepted cannot produce one
            # from a finite state unless they were altered or the network overflowed
            raise DeployError(f"the policy returned a non-finite action {action} for a "
                              f"finite observation; its parameters overflow float32 at this "
                              f"state (max |obs| = {float(np.max(np.abs(obs))):.3g}) or were "
                              "altered; do not use this artifact there")
        self._check_action(action)
        info = {"intervened": bool(triggered), "policy_action": policy_action,
                "worst_safety_value": float(worst),
                "env_action": None if getattr(self, "env_low", None) is None
                else self.to_env_units(action)}
        return action, info

    def to_env_units(self, action) -> np.ndarray:
        """An action of the agents' [-1, 1] box in the env's own units, by the same linear
        map the trainer applied (``low + (a + 1) / 2 (high - low)``). The same action
        for tasks whose box is [-1, 1]; for an artifact exported before the env's box was
        recorded, an error rather than a guess."""
        if getattr(self, "env_low", None) is None:
            raise DeployError("this artifact does not record the env's action box (exported "
                              "by an older case-rl): map a in [-1, 1] onto your box with "
                              "low + (a + 1) / 2 * (high - low), or export the run again")
        a = np.asarray(action, np.float64)
        return self.env_low + (a + 1.0) * 0.5 * (self.env_high - self.env_low)

    def _check_action(self, action: np.ndarray) -> None:
        # nothing is clipped: an action of the wrong shape or outside the box the policy
        # was trained on means the artifact is not what export wrote
        if action.shape != (self.act_dim,):
            raise DeployError(f"the artifact returned an action of shape {action.shape}, "
                              f"not ({self.act_dim},) as its meta.json says; it was altered "
                              "or is damaged: export the run again")
        if np.any(action < self.low) or np.any(action > self.high):
            raise DeployError(f"the artifact returned the action {action}, outside its box "
                              f"[{self.low}, {self.high}]; nothing is clipped: it was altered "
                              "or is damaged: export the run again")


class callable_decision:  # noqa: N801 (a function-like wrapper)
    """A deserialised decision, called through ``jax.jit``: ``Exported.call`` outside jit
    dispatches ~2x slower than the in-process decision (measured with ``case-rl bench``);
    under one jit it is one cached executable call. ``.call(obs)`` as ``Exported``."""

    def __init__(self, exported):
        import jax

        self.exported = exported
        self.call = jax.jit(exported.call)


def load(path: str | Path) -> DeployedPolicy:
    path = Path(path)
    if not path.exists():
        raise RunFilesError(f"{path}: no such artifact (write one with 'case-rl export')")
    if path.is_dir():
        raise DeployError(f"{path} is a directory; give the artifact file written by "
                          "'case-rl export' (e.g. policy.zip)")
    try:
        with zipfile.ZipFile(path) as z:
            meta_bytes = z.read("meta.json")
            names = set(z.namelist())
            meta_digest = z.read("meta.json.sha256").decode() \
                if "meta.json.sha256" in names else None
            meta = json.loads(meta_bytes)
            blobs = {k: z.read(k) for k in meta.get("sha256", {}) if k in names}
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError,
            AttributeError, TypeError, OSError) as e:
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
