"""TD(lambda) returns (section 3.1), as in Dreamer."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def td_lambda_returns(rewards, values, discounts, lam: float):
    """R_t = r_t + disc_t ((1 - lam) v(s_{t+1}) + lam R_{t+1}),  R_H = v(s_H).

    ``rewards`` and ``discounts`` are [H, ...], ``values`` is [H + 1, ...] (the states
    s_0..s_H). ``discounts`` is gamma (1 - d_t) for the task critic and gamma_safe for
    the safety critic, which ignores termination. The paper's printed v(s_t) inside the
    bracket is read as v(s_{t+1}), the bootstrap of the next state (Dreamer's form).
    Returns [H, ...]: R_0..R_{H-1}.
    """
    def backward(next_return, xs):
        r, disc, v_next = xs
        ret = r + disc * ((1.0 - lam) * v_next + lam * next_return)
        return ret, ret

    _, returns = jax.lax.scan(backward, values[-1], (rewards, discounts, values[1:]),
                              reverse=True)
    return returns


def reward_discounts(gamma: float, term_prob):
    """gamma (1 - d_t) for the task critic's targets."""
    return gamma * (1.0 - term_prob)


def safety_discounts(gamma_safe: float, term_prob, uses_termination: bool):
    """gamma_safe alone (paper); with ``uses_termination`` the figure-5a variant."""
    if uses_termination:
        return gamma_safe * (1.0 - term_prob)
    return jnp.full_like(term_prob, gamma_safe)
