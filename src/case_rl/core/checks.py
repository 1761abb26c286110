"""Divergence checks every learner runs inside its jitted update."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

# a pre-tanh actor output this large is tanh-saturated with a float32 gradient of exactly
# 0 around it: the actor can no longer learn (every action at a bound), and its
# log-probabilities poison the critic targets an update later. Every learner counts it as
# the actor's divergence, so the actor is named.
SATURATED = 1e6


def all_finite(tree) -> jnp.ndarray:
    """True when every array leaf of ``tree`` is finite (one fused reduction)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if eqx.is_array(x)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def fail_closed(action, certified):
    """``action`` where ``certified``, else NaN: a safety mechanism that cannot certify a
    decision (a non-finite safety value or plan) returns no action that could be sent on
    by mistake; the agents' ``act`` and ``case_rl.deploy`` raise SafetyFilterError on it."""
    return jnp.where(certified, action, jnp.nan)
