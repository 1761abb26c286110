"""TD(lambda) returns of section 3.1 against hand-computed sequences."""

import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.core.returns import reward_discounts, safety_discounts, td_lambda_returns


def test_td_lambda_hand_computed_no_termination():
    r = jnp.array([1.0, 2.0, 3.0])
    v = jnp.array([0.5, 1.0, 1.5, 2.0])  # v(s_0..s_3)
    gamma, lam = 0.9, 0.5
    disc = reward_discounts(gamma, jnp.zeros(3))
    # by hand, backwards from R_3 = v_3 = 2
    r2 = 3 + 0.9 * (0.5 * 2.0 + 0.5 * 2.0)  # 4.8
    r1 = 2 + 0.9 * (0.5 * 1.5 + 0.5 * r2)  # 2 + 0.9 * (0.75 + 2.4) = 4.835
    r0 = 1 + 0.9 * (0.5 * 1.0 + 0.5 * r1)
    np.testing.assert_allclose(td_lambda_returns(r, v, disc, lam), [r0, r1, r2], rtol=1e-6)


def test_td_lambda_termination_cuts_bootstrap():
    r = jnp.array([1.0, 2.0, 3.0])
    v = jnp.array([0.5, 1.0, 1.5, 2.0])
    d = jnp.array([0.0, 1.0, 0.0])  # the transition s_1 -> s_2 terminates
    out = td_lambda_returns(r, v, reward_discounts(0.9, d), 0.5)
    r2 = 3 + 0.9 * 2.0
    r1 = 2.0  # nothing after a terminal transition
    r0 = 1 + 0.9 * (0.5 * 1.0 + 0.5 * r1)
    np.testing.assert_allclose(out, [r0, r1, r2], rtol=1e-6)


def test_lambda_one_and_zero_limits():
    r = jnp.array([1.0, 1.0])
    v = jnp.array([0.0, 5.0, 7.0])
    disc = jnp.full(2, 0.5)
    # lambda = 0: one-step targets r + gamma v(s')
    np.testing.assert_allclose(td_lambda_returns(r, v, disc, 0.0), [1 + 2.5, 1 + 3.5])
    # lambda = 1: Monte-Carlo return bootstrapped at the end
    np.testing.assert_allclose(td_lambda_returns(r, v, disc, 1.0), [1 + 0.5 * (1 + 3.5), 4.5])


def test_safety_target_ignores_termination():
    d = jnp.array([0.0, 1.0, 0.3])
    np.testing.assert_allclose(safety_discounts(0.9, d, uses_termination=False), [0.9] * 3)
    np.testing.assert_allclose(safety_discounts(0.9, d, uses_termination=True),
                               [0.9, 0.0, 0.63], rtol=1e-6)
    costs = jnp.array([0.0, 1.0, 1.0])
    v = jnp.array([0.0, 0.0, 4.0, 4.0])
    paper = td_lambda_returns(costs, v, safety_discounts(0.9, d, False), 0.75)
    variant = td_lambda_returns(costs, v, safety_discounts(0.9, d, True), 0.75)
    # the figure-5a variant under-estimates the cost-to-go before the terminal state
    assert float(paper[1]) == pytest.approx(1 + 0.9 * (0.25 * 4 + 0.75 * paper[2]))
    assert float(variant[1]) == pytest.approx(1.0)
    assert float(paper[1]) > float(variant[1])


def test_safety_target_starts_with_the_state_own_cost():
    """C(s_t) = I(s_t) + gamma_safe (...) (appendix A): the cost sequence of the safety
    target is I(s_0) (the start's, from the buffer), then the model's I of each reached
    state; the reward target keeps the transition reward r_t."""
    from case_rl.agents.case.config import CriticConfig
    from case_rl.agents.case.critics import member_returns
    from case_rl.agents.case.imagination import Trajectory

    h, n = 2, 1
    transition_cost = jnp.array([[[1.0], [0.0]]])  # [B=1, H, N]: I(s_1) = 1, I(s_2) = 0
    start_cost = jnp.array([[0.0]])
    state_costs = jnp.concatenate([start_cost[:, None], transition_cost[:, :-1]], axis=1)
    traj = Trajectory(states=jnp.zeros((1, h + 1, n, 3)), actions=jnp.zeros((1, h, n, 1)),
                      log_probs=jnp.zeros((1, h, n)), rewards=jnp.ones((1, h, n)),
                      costs=transition_cost, terminations=jnp.zeros((1, h, n)),
                      state_costs=state_costs)
    cfg = CriticConfig(safety_gamma=0.9, safety_td_lambda=0.5, gamma=0.9, td_lambda=0.5)
    vs = jnp.array([[[0.0], [2.0], [4.0]]])  # v_safe(s_0..s_2)
    _, cost_returns = member_returns(traj, jnp.zeros((1, h + 1, n)), vs, cfg)
    c1 = 1.0 + 0.9 * 4.0  # I(s_1) = 1, then bootstrap v(s_2)
    c0 = 0.0 + 0.9 * (0.5 * 2.0 + 0.5 * c1)  # I(s_0) = 0
    np.testing.assert_allclose(cost_returns[0, :, 0], [c0, c1], rtol=1e-6)


def _one_member_rollout(starts, start_costs=None, cost_fn=None):
    """``imagine`` through one member of a small random model (obs 3, act 1), fixed keys."""
    import jax

    from case_rl.agents.case.config import ActorConfig
    from case_rl.agents.case.imagination import imagine
    from case_rl.config import ModelConfig
    from case_rl.core.policy import init_policy
    from case_rl.models.dynamics import identity_stats, init_model
    from case_rl.models.networks import member

    mcfg, acfg = ModelConfig(ensemble_size=2, hidden_units=16, hidden_layers=2), ActorConfig()
    net = member(init_model(jax.random.PRNGKey(0), 3, 1, mcfg), 0)
    policy = init_policy(jax.random.PRNGKey(1), 3, 1, acfg)
    return imagine(policy, net, identity_stats(3, 1), starts, jax.random.PRNGKey(2), 5, acfg,
                   mcfg, start_costs, cost_fn)


def test_imagined_state_costs_are_start_cost_then_predicted_costs():
    starts = jnp.zeros((4, 3))
    start_costs = jnp.array([0.0, 1.0, 0.0, 1.0])
    traj = _one_member_rollout(starts, start_costs)
    np.testing.assert_array_equal(traj.state_costs[0], start_costs)
    np.testing.assert_array_equal(traj.state_costs[1:], traj.costs[:-1])
    safe = _one_member_rollout(starts)
    np.testing.assert_array_equal(safe.state_costs[0], 0.0)  # safe starts by default


def test_known_cost_source_uses_the_task_cost_of_each_imagined_state():
    starts = jnp.linspace(-1.0, 1.0, 12).reshape(4, 3)
    cost_fn = lambda s: (s[..., 0] > 0.0).astype(s.dtype)  # noqa: E731
    traj = _one_member_rollout(starts, jnp.zeros(4), cost_fn)
    np.testing.assert_array_equal(traj.costs, cost_fn(traj.states[1:]))  # I(s_{t+1})
    np.testing.assert_array_equal(traj.state_costs[1:], cost_fn(traj.states[1:-1]))
    learned = _one_member_rollout(starts, jnp.zeros(4))
    np.testing.assert_array_equal(learned.states, traj.states)  # same rollout, other costs
    assert not np.array_equal(learned.costs, traj.costs)
