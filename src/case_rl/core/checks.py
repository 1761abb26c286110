"""Divergence checks every learner runs inside its jitted update."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


def all_finite(tree) -> jnp.ndarray:
    """True when every array leaf of ``tree`` is finite (one fused reduction)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if eqx.is_array(x)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)
