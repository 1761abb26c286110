"""Checks of values handed to case-rl, with NumPy alone (``case_rl.deploy`` uses them too)."""

from __future__ import annotations

import numpy as np

from case_rl.errors import InputError


def as_float32_observation(obs, obs_dim: int, where: str = "") -> np.ndarray:
    """``obs`` as a finite float32 vector of ``obs_dim`` entries, or an InputError that says
    which of shape, NaN/inf or float32's range was wrong."""
    try:
        wide = np.asarray(obs, np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"observation is not an array of numbers ({e})") from None
    if wide.shape != (obs_dim,):
        raise InputError(f"observation shape {wide.shape} != ({obs_dim},) expected{where}")
    if not np.all(np.isfinite(wide)):
        raise InputError(f"observation has NaN/inf entries: {wide}")
    if np.any(np.abs(wide) > np.finfo(np.float32).max):
        raise InputError(f"observation entries beyond float32's range (max |x| = "
                         f"{float(np.max(np.abs(wide))):.3g} > 3.4e38): {wide}")
    return wide.astype(np.float32)
