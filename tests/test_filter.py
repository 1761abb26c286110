"""Trigger eq. (4) and filter objective eq. (5) on a hand-built linear system.

Two members: s' = s + k_i a with k = (1, 0.5); safety critic i: v_i(s) = s; base policy
pi(s) = 0.5 (it pushes towards the unsafe side). Every number below is worked by hand.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from case_rl.agents.case.config import FilterConfig
from case_rl.agents.case.safety_filter import (
    FilterFns,
    aggregate_members,
    in_recovery_set,
    optimise_plan,
    rollout_safety_values,
    safety_filter,
    safety_filter_objective,
    search_step_sizes,
    step_size_search,
)
from case_rl.config import ConfigError

K = jnp.array([1.0, 0.5])  # member dynamics gains (stacked "models")
W = jnp.array([1.0, 1.0])  # member critic weights (stacked "critics")
FNS = FilterFns(dynamics=lambda k, s, a: s + k * a[0],
                safety_value=lambda w, s: w * s,
                policy=lambda s: jnp.array([0.5]))
S0 = jnp.asarray(1.0)
H = 3  # u_t, u_{t+1} planned (plans of length 2), base policy in the tail step


def test_rollout_uses_plan_then_base_policy():
    plan = jnp.array([[0.5], [0.5]])
    values, actions = rollout_safety_values(plan, H, S0, K, W, FNS)
    np.testing.assert_allclose(values, [[1, 1.5, 2, 2.5], [1, 1.25, 1.5, 1.75]])
    np.testing.assert_allclose(actions[:, 2, 0], [0.5, 0.5])


def test_objective_and_gradient_eq5_by_hand():
    plan = jnp.full((2, 1), 0.5)
    # max over members is member 0: 1 + 1.5 + 2 + 2.5
    assert float(safety_filter_objective(plan, H, S0, K, W, FNS, "max")) == 7.0
    grad = jax.grad(lambda p: safety_filter_objective(p, H, S0, K, W, FNS, "max"))(plan)
    # d/du_t hits s_{t+1}, s_{t+2}, s_{t+3} with gain k_0 = 1; d/du_{t+1} two states;
    # the tail action is the policy's, so no gradient
    np.testing.assert_allclose(grad[:, 0], [3.0, 2.0])
    grad_mean = jax.grad(
        lambda p: safety_filter_objective(p, H, S0, K, W, FNS, "mean"))(plan)
    np.testing.assert_allclose(grad_mean[:, 0], [3 * 0.75, 2 * 0.75])


def test_trigger_on_hand_built_values_max_vs_mean():
    values = jnp.array([[0.1, 0.2], [0.3, 0.6]])  # [members, steps]
    assert bool(in_recovery_set(values, 0.5, "max"))  # worst member reaches 0.6
    assert not bool(in_recovery_set(values, 0.5, "mean"))  # mean peaks at 0.4
    assert not bool(in_recovery_set(values, 0.61, "max"))
    np.testing.assert_allclose(aggregate_members(values, "mean"), [0.2, 0.4])
    with pytest.raises(ValueError, match="pessimism"):
        aggregate_members(values, "min")


@pytest.mark.parametrize("optimizer", ["sgd", "adam", "search"])
def test_optimised_plan_beats_base_policy_and_stays_in_box(optimizer):
    cfg = FilterConfig(horizon=3, plan_steps=2, optimization_steps=50, learning_rate=0.1,
                       optimizer=optimizer)
    base = float(safety_filter_objective(jnp.full((1, 1), 0.5), H, S0, K, W, FNS))
    assert base == 7.0  # the base policy alone
    plan, value = optimise_plan(jnp.full((2, 1), 0.5), H, S0, K, W, FNS, cfg)
    assert float(value) < base
    assert np.all(np.abs(np.asarray(plan)) <= 1.0)
    # optimum in the box is u = (-1, -1): member0 1, 0, -1, -0.5; member1 1, .5, 0, .25
    np.testing.assert_allclose(plan[:2, 0], [-1.0, -1.0])
    assert float(value) == pytest.approx(1 + 0.5 + 0 + 0.25)


def test_safety_filter_triggers_and_applies_first_planned_action():
    cfg = FilterConfig(horizon=3, plan_steps=2)
    out = safety_filter(jnp.array([0.5]), S0, K, W, FNS, cfg, eps_safe=2.0)
    assert bool(out.triggered)  # worst value 2.5 >= 2
    assert float(out.worst_value) == pytest.approx(2.5)
    assert float(out.action[0]) == pytest.approx(-1.0)
    assert float(out.plan_objective) < float(out.base_objective)
    calm = safety_filter(jnp.array([0.5]), S0, K, W, FNS, cfg, eps_safe=3.0)
    assert not bool(calm.triggered)
    assert float(calm.action[0]) == 0.5  # the policy's own action passes unchanged


def test_without_base_policy_tail_the_whole_horizon_is_planned():
    cfg = FilterConfig(horizon=3, plan_steps=2, base_policy_tail=False)
    out = safety_filter(jnp.array([0.5]), S0, K, W, FNS, cfg, eps_safe=0.0)
    # all three actions planned: u = -1 everywhere, member0 1, 0, -1, -2 / member1 1,.5,0,-.5
    assert float(out.plan_objective) == pytest.approx(1 + 0.5 + 0 - 0.5)


def test_step_size_search_picks_the_best_size_by_hand():
    # f(p) = (p - 0.3)^2 from p = 1: gradient 1.4; sizes 0.125 * 2^(-2..5) include 0.5,
    # which lands exactly on the minimum in one iteration: 1 - 0.5 * 1.4 = 0.3
    cfg = FilterConfig(optimizer="search", optimization_steps=1, learning_rate=0.125)
    np.testing.assert_allclose(search_step_sizes(cfg),
                               [0.03125, 0.0625, 0.125, 0.25, 0.5, 1, 2, 4])
    f = jax.value_and_grad(lambda p: jnp.sum((p - 0.3) ** 2))
    plan, value = step_size_search(f, jnp.ones((1, 1)), cfg)
    np.testing.assert_allclose(plan, [[0.3]], atol=1e-7)
    assert float(value) == pytest.approx(0.0, abs=1e-12)


def test_step_size_search_never_rises_and_stays_at_a_box_corner():
    # the gradient of f(p) = -p pushes out of the box: one iteration reaches the corner
    # p = 1, after which no candidate improves and the plan stays there
    cfg = FilterConfig(optimizer="search", optimization_steps=20, learning_rate=0.1)
    f = jax.value_and_grad(lambda p: -jnp.sum(p))
    plan, value = step_size_search(f, jnp.full((2, 1), -0.5), cfg)
    np.testing.assert_allclose(plan, [[1.0], [1.0]])
    assert float(value) == -2.0
    # a start that is already optimal is returned unchanged with its own value
    plan, value = step_size_search(f, jnp.ones((2, 1)), cfg)
    np.testing.assert_allclose(plan, [[1.0], [1.0]])
    assert float(value) == -2.0


# Termination counted (filter.terminal_value, not in the paper): P(d = 1) of a transition
# is (1 - a) / 4, so the safest action for the critic (a = -1) ends the episode half the
# time. Every number below is worked by hand.
FNS_TERM = FNS._replace(dynamics_with_termination=lambda k, s, a: (
    FNS.dynamics(k, s, a), (1.0 - a[0]) / 4.0))


def test_termination_counted_as_absorbing_terminal_value_by_hand():
    plan = jnp.full((2, 1), 0.5)  # P(d) = 0.125 on every step, tail policy included
    values, _ = rollout_safety_values(plan, H, S0, K, W, FNS_TERM, terminal_value=10.0)
    alive = np.array([1.0, 0.875, 0.875**2, 0.875**3])
    for member, v in enumerate([[1, 1.5, 2, 2.5], [1, 1.25, 1.5, 1.75]]):
        np.testing.assert_allclose(values[member], alive * v + (1 - alive) * 10.0, rtol=1e-6)
    # member 0: 1 + 2.5625 + 3.875 + 4.9755859375
    assert float(safety_filter_objective(plan, H, S0, K, W, FNS_TERM, "max", 10.0)) == (
        pytest.approx(12.4130859375))
    # None is the paper's eq. (5): the termination function is not read
    assert float(safety_filter_objective(plan, H, S0, K, W, FNS_TERM, "max", None)) == 7.0
    with pytest.raises(ValueError, match="termination"):
        rollout_safety_values(plan, H, S0, K, W, FNS, terminal_value=10.0)


def test_counting_termination_keeps_the_plan_from_ending_the_episode():
    # Termination ignored, the plan goes to the bound a = -1 (P(d) = 0.5 a step); counted
    # at 10, that plan scores worse than one that keeps the episode alive.
    cfg = FilterConfig(horizon=3, plan_steps=2, optimization_steps=50, learning_rate=0.1,
                       optimizer="sgd", terminal_value=10.0)
    plan, value = optimise_plan(jnp.full((2, 1), 0.5), H, S0, K, W, FNS_TERM, cfg)
    to_bound = float(safety_filter_objective(jnp.full((2, 1), -1.0), H, S0, K, W, FNS_TERM,
                                             "max", 10.0))
    assert float(value) < to_bound
    assert float(plan[0, 0]) > -0.9
    out = safety_filter(jnp.array([0.5]), S0, K, W, FNS_TERM, cfg, eps_safe=2.0)
    assert bool(out.triggered)
    assert float(out.plan_objective) < float(out.base_objective)


@pytest.mark.parametrize("task,expected", [
    ("quad2d-track", 10.0), ("SafetyHopperVelocity-v1", 10.0), ("SafetyAntVelocity-v1", 10.0),
    ("rwrl-walker", None), ("SafetyHalfCheetahVelocity-v1", None)])
def test_the_filter_counts_termination_where_the_task_can_terminate(task, expected):
    # filter.terminal_value="task" (the default): 1 / (1 - safety_gamma) where an episode
    # can end early, the paper's filter (termination ignored) where it cannot
    from case_rl.agents.case import CASEConfig
    from case_rl.envs import get_spec

    spec = get_spec(task)
    got = CASEConfig().for_task(spec).filter.terminal_value
    assert got == (pytest.approx(expected) if expected is not None else None)
    at_08 = CASEConfig().with_overrides(["critic.safety_gamma=0.8"]).for_task(spec)
    assert at_08.filter.terminal_value == (pytest.approx(5.0) if expected else None)
    # a value set by hand is kept, on any task; the paper's preset ignores termination
    for value, kept in (("3", 3.0), ("null", None)):
        cfg = CASEConfig().with_overrides([f"filter.terminal_value={value}"])
        assert cfg.for_task(spec).filter.terminal_value == kept
    from case_rl.algos import PRESETS
    paper = CASEConfig().with_overrides(PRESETS["case-paper"][1])
    assert paper.for_task(spec).filter.terminal_value is None


def test_an_agent_built_for_a_terminating_task_reads_its_termination_head():
    from conftest import TINY

    from case_rl.agents.case import CASEConfig
    from case_rl.agents.case.agent import CASEAgent
    from case_rl.envs import get_spec

    cfg = CASEConfig().with_overrides(TINY)  # train.task: quad2d-stab, which terminates
    assert cfg.filter.terminal_value == "task"
    assert FilterConfig().terminal_value is None  # the section alone is the paper's filter
    with pytest.raises(ValueError, match="derived from the task"):
        safety_filter(jnp.array([0.5]), S0, K, W, FNS_TERM,
                      FilterConfig(horizon=3, plan_steps=2, terminal_value="task"), 2.0)
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), eps_safe=0.5, cost_limit=0.1)
    assert agent.cfg.filter.terminal_value == pytest.approx(10.0)
    rwrl = CASEAgent(cfg, 5, 1, jax.random.PRNGKey(0), 0.5, 0.1, get_spec("rwrl-cartpole"))
    assert rwrl.cfg.filter.terminal_value is None
    with pytest.raises(ConfigError, match="accepted: a number, or 'task' or null"):
        CASEConfig().with_overrides(["filter.terminal_value=always"])


@pytest.mark.parametrize("bias,clipped", [(-3.0, 0.0), (4.0, 4.0), (50.0, 10.0)])
def test_clip_values_bounds_what_the_filter_reads_to_the_safety_range(bias, clipped):
    # a safety critic that outputs `bias` everywhere; with filter.clip_values the filter
    # reads it within [0, 1 / (1 - gamma_safe)] = [0, 10] at Table 3's gamma_safe 0.9
    import equinox as eqx
    from conftest import TINY

    from case_rl.agents.case import CASEConfig
    from case_rl.agents.case.agent import CASEAgent, filter_fns

    def reads(clip: bool, value: float):
        cfg = CASEConfig().with_overrides(TINY + [f"filter.clip_values={str(clip).lower()}"])
        agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), eps_safe=0.5, cost_limit=0.1)
        last = agent.params.safety.layers[-1]
        p = eqx.tree_at(lambda q: (q.safety.layers[-1].weight, q.safety.layers[-1].bias),
                        agent.params,
                        (jnp.zeros_like(last.weight), jnp.full_like(last.bias, value)))
        member = jax.tree_util.tree_map(lambda x: x[0] if eqx.is_array(x) else x, p.safety)
        return float(filter_fns(p, cfg).safety_value(member, jnp.zeros(6)))

    assert reads(False, bias) == pytest.approx(bias)
    assert reads(True, bias) == pytest.approx(clipped)
    assert np.isnan(reads(True, float("nan")))  # a NaN still fails closed


def test_worst_rank_reads_the_kth_worst_member_in_eq4_and_eq5():
    values = jnp.array([[0.1, 0.9], [0.3, 0.6], [0.2, 0.4]])  # [members, steps]
    np.testing.assert_allclose(aggregate_members(values, "max", rank=2), [0.2, 0.6])
    np.testing.assert_allclose(aggregate_members(values, "max", rank=3), [0.1, 0.4])
    # one member alone at 0.9 fires the paper's trigger, not one that needs two to agree
    assert bool(in_recovery_set(values, 0.7, "max"))
    assert not bool(in_recovery_set(values, 0.7, "max", rank=2))
    # eq. (5) with two members at rank 2: the better member (k = 0.5) is summed,
    # 1 + 1.25 + 1.5 + 1.75, and its gradient is half the worst member's (3, 2)
    plan = jnp.full((2, 1), 0.5)
    assert float(safety_filter_objective(plan, H, S0, K, W, FNS, "max", None, 2)) == 5.5
    grad = jax.grad(lambda p: safety_filter_objective(p, H, S0, K, W, FNS, "max", None, 2))(
        plan)
    np.testing.assert_allclose(grad[:, 0], [1.5, 1.0])


@pytest.mark.parametrize("bad", [jnp.nan, jnp.inf, -jnp.inf])
def test_worst_rank_does_not_rank_a_non_finite_member_away(bad):
    values = jnp.array([[0.1, bad], [0.3, 0.2], [0.2, 0.1]])
    agg = aggregate_members(values, "max", rank=2)
    assert float(agg[0]) == pytest.approx(0.2) and np.isnan(float(agg[1]))
    assert bool(in_recovery_set(values, 1e9, "max", rank=2))  # fails closed


def test_worst_rank_is_validated():
    from case_rl.agents.case.config import CASEConfig
    with pytest.raises(ConfigError, match="worst_rank"):
        CASEConfig().with_overrides(["filter.worst_rank=0"])
    with pytest.raises(ConfigError, match="worst_rank"):
        CASEConfig().with_overrides(["filter.worst_rank=2", "filter.pessimism=mean"])
    with pytest.raises(ConfigError, match="ensemble_size"):
        CASEConfig().with_overrides(["filter.worst_rank=8"])
    assert CASEConfig().with_overrides(["filter.worst_rank=2"]).filter.worst_rank == 2


def test_proximity_keeps_the_plan_where_the_slope_pays_for_it_by_hand():
    # member 0 stays the worst, so eq. (5) + rho ||u - 0.5||^2 is 3 u_t + 2 u_{t+1} + 4.5
    # + rho ((u_t - .5)^2 + (u_{t+1} - .5)^2): minimum u = (0.5 - 3 / (2 rho), 0.5 - 1 / rho)
    cfg = FilterConfig(horizon=3, plan_steps=2, proximity=4.0)
    plan, value = optimise_plan(jnp.full((2, 1), 0.5), H, S0, K, W, FNS, cfg)
    np.testing.assert_allclose(plan[:, 0], [0.125, 0.25], atol=1e-5)
    # the value returned is eq. (5) of that plan, without the proximity term
    assert float(value) == pytest.approx(1 + 1.125 + 1.375 + 1.875, abs=1e-4)
    out = safety_filter(jnp.array([0.5]), S0, K, W, FNS, cfg, eps_safe=2.0)
    assert float(out.action[0]) == pytest.approx(0.125, abs=1e-5)
    far = safety_filter(jnp.array([0.5]), S0, K, W, FNS, FilterConfig(horizon=3, plan_steps=2),
                        eps_safe=2.0)
    assert float(far.action[0]) == pytest.approx(-1.0)  # without it: the box's bound


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), 10.0])
def test_proximity_refuses_negative_non_finite_or_overshooting_weights(bad):
    with pytest.raises(ConfigError, match="filter.proximity"):
        FilterConfig(proximity=bad).validate()


def test_excess_only_stops_the_plan_where_the_trigger_would_no_longer_fire():
    # from u = (0.5, 0.5) member 0's values are 1, 1.5, 2, 2.5; below eps_safe = 1.5 on
    # every step needs u_t + u_{t+1} <= 0, where eq. (5) as printed runs on to (-1, -1)
    cfg = FilterConfig(horizon=3, plan_steps=2, excess_only=True)
    plan, value = optimise_plan(jnp.full((2, 1), 0.5), H, S0, K, W, FNS, cfg, eps_safe=1.5)
    total = float(plan[0, 0] + plan[1, 0])
    assert -0.1 <= total <= 1e-5  # stopped within one step (0.1 * gradient) of the boundary
    assert float(plan.min()) > -0.2
    values, _ = rollout_safety_values(plan, H, S0, K, W, FNS)
    assert float(values.max()) <= 1.5 + 1e-5
    # the value returned is eq. (5) as printed, at that plan
    assert float(value) == pytest.approx(float(
        safety_filter_objective(plan, H, S0, K, W, FNS, "max")), abs=1e-5)
    with pytest.raises(ValueError, match="eps_safe"):
        optimise_plan(jnp.full((2, 1), 0.5), H, S0, K, W, FNS, cfg)
    out = safety_filter(jnp.array([0.5]), S0, K, W, FNS, cfg, eps_safe=1.5)
    assert float(out.action[0]) == pytest.approx(float(plan[0, 0]), abs=1e-6)
