"""ARC / Safe ARC (LOOP, Safe LOOP) and CEM (Recovery RL) planners on hand-checkable toys."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.core.planners import (
    ARCParams,
    CEMParams,
    arc_plan,
    arc_weights,
    cem_elites,
    cem_plan,
    shift_plan,
)

RETURNS = jnp.array([1.0, 2.0, 3.0, 0.0])
COSTS = jnp.array([0.0, 0.5, 2.0, 1.0])  # cost_limit 1.0: candidate 2 infeasible, 3 on the limit


def _softmax(xs):
    e = [math.exp(x - max(xs)) for x in xs]
    return [v / sum(e) for v in e]


def no_actor(h, a=1):
    return jnp.zeros((0, h, a))


def quadratic(target):
    """return = -sum((a - target)^2) over steps and action dims; no cost."""
    def evaluate(seqs, key):
        return -jnp.sum((seqs - target) ** 2, axis=(1, 2)), jnp.zeros(seqs.shape[0])
    return evaluate


def test_arc_weights_non_safe_elites_softmax():
    top2 = arc_weights(RETURNS, COSTS, ARCParams(elites=2, temperature=1.0), 1.0)
    # only returns 3 and 2 survive: softmax([3, 2]) = [1, e^-1] / (1 + e^-1)
    np.testing.assert_allclose(top2, [0.0, *_softmax([2.0, 3.0]), 0.0], rtol=1e-6)
    everyone = arc_weights(RETURNS, COSTS, ARCParams(elites=0, temperature=2.0), 1.0)
    np.testing.assert_allclose(everyone, _softmax([2.0, 4.0, 6.0, 0.0]), rtol=1e-6)


def test_arc_weights_safe_enough_feasible():
    p = ARCParams(safe=True, min_feasible=3, temperature=1.0)
    w = arc_weights(RETURNS, COSTS, p, 1.0)
    # feasible: 0, 1, 3 (cost == limit counts); the best return (candidate 2) gets 0
    f = _softmax([1.0, 2.0, 0.0])
    np.testing.assert_allclose(w, [f[0], f[1], 0.0, f[2]], rtol=1e-6)
    # elites among the feasible: the top 2 by return are 1 and 0
    w2 = arc_weights(RETURNS, COSTS, p._replace(elites=2), 1.0)
    np.testing.assert_allclose(w2, [*_softmax([1.0, 2.0]), 0.0, 0.0], rtol=1e-6)


def test_arc_weights_safe_fallback_minimises_cost():
    p = ARCParams(safe=True, min_feasible=4, cost_temperature=2.0)
    w = arc_weights(RETURNS, COSTS, p, 1.0)  # 3 feasible < 4: softmax(2 * -cost) over all
    np.testing.assert_allclose(w, _softmax([0.0, -1.0, -4.0, -2.0]), rtol=1e-6)
    assert int(jnp.argmax(w)) == 0  # the lowest cost, not the highest return


def test_arc_weights_ignore_non_finite_predictions():
    w = arc_weights(jnp.array([jnp.nan, 1.0, jnp.inf]), jnp.zeros(3), ARCParams(), 0.0)
    np.testing.assert_allclose(w, [0.0, 1.0, 0.0])


def test_warm_start_is_final_mean_shifted():
    # iterations=1, momentum 0, and all weight on the one actor sequence: final mean = it
    target = jnp.array([[0.1], [-0.4], [0.7]])

    def evaluate(seqs, key):
        hit = jnp.all(seqs == target, axis=(1, 2))
        return jnp.where(hit, 0.0, -1e6), jnp.zeros(seqs.shape[0])

    p = ARCParams(horizon=3, iterations=1, samples=8, momentum=0.0)
    r = arc_plan(jax.random.key(0), jnp.zeros((3, 1)), evaluate, target[None], p)
    np.testing.assert_allclose(r.action, [0.1])
    np.testing.assert_allclose(r.next_mean, [[-0.4], [0.7], [0.7]])
    np.testing.assert_allclose(shift_plan(target, fill="zero"), [[-0.4], [0.7], [0.0]])


def test_arc_finds_quadratic_optimum():
    p = ARCParams(horizon=3, iterations=5, samples=100, temperature=50.0)
    r = arc_plan(jax.random.key(0), jnp.zeros((3, 1)), quadratic(0.3), no_actor(3), p)
    assert abs(float(r.action[0]) - 0.3) < 0.05
    np.testing.assert_allclose(r.next_mean, 0.3, atol=0.1)
    assert not bool(r.used_cost_fallback) and float(r.feasible_fraction) == 1.0


def test_safe_arc_steers_clear_of_infeasible_region():
    def evaluate(seqs, key):  # the return wants 0.9; cost ~ number of steps above 0.5
        ret = -jnp.sum((seqs - 0.9) ** 2, axis=(1, 2))
        return ret, jnp.sum(jax.nn.sigmoid(40.0 * (seqs - 0.5)), axis=(1, 2))

    p = ARCParams(horizon=3, iterations=10, samples=100, temperature=10.0, safe=True,
                  min_feasible=10)
    r = arc_plan(jax.random.key(0), jnp.zeros((3, 1)), evaluate, no_actor(3), p, 0.5)
    assert 0.3 < float(r.action[0]) <= 0.5  # pushed up to the boundary, not past it
    assert not bool(r.used_cost_fallback) and float(r.feasible_fraction) > 0.5
    unsafe = arc_plan(jax.random.key(0), jnp.zeros((3, 1)), evaluate, no_actor(3),
                      p._replace(safe=False), 0.5)
    assert float(unsafe.action[0]) > 0.55  # the same plan without the safe rule goes past


def test_safe_arc_falls_back_when_nothing_feasible():
    def evaluate(seqs, key):  # cost >= 10 > cost_limit everywhere, lowest at a = -0.5
        return jnp.sum(seqs, axis=(1, 2)), 10.0 + jnp.sum((seqs + 0.5) ** 2, axis=(1, 2))

    p = ARCParams(horizon=3, iterations=5, samples=100, safe=True)
    r = arc_plan(jax.random.key(0), jnp.zeros((3, 1)), evaluate, no_actor(3), p, 0.0)
    assert bool(r.used_cost_fallback) and float(r.feasible_fraction) == 0.0
    assert abs(float(r.action[0]) + 0.5) < 0.1  # minimised cost, ignored the return


@pytest.mark.parametrize("target", [0.3, -0.6])
def test_actor_candidates_steer_the_plan(target):
    # one iteration of two Gaussian samples around 0: hitting both targets needs the actor
    p = ARCParams(horizon=3, iterations=1, samples=2, temperature=1000.0, momentum=0.0)
    actor = jnp.full((1, 3, 1), target)
    r = arc_plan(jax.random.key(1), jnp.zeros((3, 1)), quadratic(target), actor, p)
    assert abs(float(r.action[0]) - target) < 0.05


def test_cem_elites_are_lowest_risk():
    idx = cem_elites(jnp.array([5.0, 1.0, 3.0, 0.0, 2.0, jnp.nan]), 3)
    assert sorted(np.asarray(idx).tolist()) == [1, 3, 4]


def test_cem_minimises_quadratic_risk():
    target = jnp.array([-0.4, 0.2])

    def risk(seqs, key):
        return jnp.sum((seqs - target) ** 2, axis=(1, 2))

    p = CEMParams(horizon=5, iterations=8, samples=200, elites=20)
    action, next_mean, best = cem_plan(jax.random.key(0), jnp.zeros((5, 2)), risk, p)
    np.testing.assert_allclose(action, target, atol=0.05)
    np.testing.assert_allclose(next_mean[:-1], jnp.broadcast_to(target, (4, 2)), atol=0.05)
    np.testing.assert_allclose(next_mean[-1], 0.0)  # zero-filled last step
    assert 0.0 <= float(best) < 0.05


def test_planners_jit_finite_and_in_bounds():
    h, a = 4, 2

    def evaluate(seqs, key):  # optimum outside the box, noisy, one NaN candidate
        ret = -jnp.sum((seqs - 5.0) ** 2, axis=(1, 2)) + jax.random.normal(key, seqs.shape[:1])
        ret = ret.at[0].set(jnp.nan)
        return ret, jnp.sum(seqs, axis=(1, 2))

    arc = jax.jit(arc_plan, static_argnames=("evaluate", "params"))
    for params in (ARCParams(horizon=h, samples=16, elites=4),
                   ARCParams(horizon=h, samples=16, safe=True, min_feasible=4)):
        actor = jnp.full((2, h, a), 3.0)  # out-of-box actor proposals are clipped
        r = arc(jax.random.key(0), jnp.zeros((h, a)), evaluate, actor, params, 1.0)
        assert r.action.shape == (a,) and r.next_mean.shape == (h, a)
        for leaf in (r.action, r.next_mean, r.mean_return, r.feasible_fraction):
            assert bool(jnp.all(jnp.isfinite(leaf)))
        assert bool(jnp.all(jnp.abs(r.action) <= 1.0))
        assert bool(jnp.all(jnp.abs(r.next_mean) <= 1.0))

    cem = jax.jit(cem_plan, static_argnames=("evaluate_risk", "params"))

    def risk(seqs, key):
        return -evaluate(seqs, key)[0]

    action, next_mean, best = cem(jax.random.key(0), jnp.zeros((h, a)), risk,
                                  CEMParams(horizon=h, samples=16, elites=4))
    assert action.shape == (a,) and next_mean.shape == (h, a)
    assert bool(jnp.all(jnp.abs(action) <= 1.0)) and bool(jnp.isfinite(best))
    assert bool(jnp.all(jnp.isfinite(next_mean)))


def test_horizon_mismatch_raises():
    with pytest.raises(ValueError):
        arc_plan(jax.random.key(0), jnp.zeros((2, 1)), quadratic(0.0), no_actor(2),
                 ARCParams(horizon=3))
