"""MLPs and ensembles of MLPs as vmapped stacks of parameters (Equinox)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

ACTIVATIONS = {
    "softsign": jax.nn.soft_sign,
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "silu": jax.nn.silu,
}


def make_mlp(key, in_size: int, out_size: int, width: int, depth: int,
             activation: str) -> eqx.nn.MLP:
    return eqx.nn.MLP(in_size, out_size, width, depth, activation=ACTIVATIONS[activation],
                      key=key)


def make_ensemble(key, members: int, in_size: int, out_size: int, width: int, depth: int,
                  activation: str) -> eqx.nn.MLP:
    """``members`` independent MLPs whose array leaves are stacked on axis 0."""
    keys = jax.random.split(key, members)
    return eqx.filter_vmap(
        lambda k: make_mlp(k, in_size, out_size, width, depth, activation))(keys)


def apply_mlp(mlp: eqx.nn.MLP, x: jnp.ndarray) -> jnp.ndarray:
    """One MLP on an input with any number of leading batch axes."""
    lead = x.shape[:-1]
    flat = x.reshape((-1, x.shape[-1]))
    out = jax.vmap(mlp)(flat)
    return out.reshape(lead + out.shape[-1:])


def apply_ensemble(ens: eqx.nn.MLP, x: jnp.ndarray) -> jnp.ndarray:
    """Member i on ``x[i]``: ``x`` has the ensemble axis first."""
    return eqx.filter_vmap(apply_mlp)(ens, x)


def member(ens, i: int):
    """Member ``i`` of a stacked ensemble, as a single module."""
    arrays, static = eqx.partition(ens, eqx.is_array)
    return eqx.combine(jax.tree_util.tree_map(lambda a: a[i], arrays), static)


def polyak_update(target, online, polyak: float):
    """target <- polyak * target + (1 - polyak) * online (array leaves only)."""
    t_arr, static = eqx.partition(target, eqx.is_array)
    o_arr, _ = eqx.partition(online, eqx.is_array)
    new = jax.tree_util.tree_map(lambda t, o: polyak * t + (1.0 - polyak) * o, t_arr, o_arr)
    return eqx.combine(new, static)
