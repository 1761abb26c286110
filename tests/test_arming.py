"""The filter armed by evidence (agents/case/arming.py): the realized safety value, the
trigger's false alarms, and the agent's arming, on hand-built cases."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY

from case_rl.agents.case import CASEConfig
from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.arming import (
    MIN_STATES,
    evidence_arms,
    evidence_disarms,
    intervention_failures,
    outcome_disarms,
    realized_safety_values,
    realized_unsafe,
    trigger_calibration,
)
from case_rl.config import ConfigError


def test_realized_safety_value_by_hand():
    # I(s) = 0, 1, 0, 1 at gamma 0.5: C_3 = 1, C_2 = 0.5, C_1 = 1 + 0.25, C_0 = 0.625
    np.testing.assert_allclose(realized_safety_values([0, 1, 0, 1], 0.5),
                               [0.625, 1.25, 0.5, 1.0])


def test_realized_unsafe_looks_as_far_ahead_as_the_trigger():
    costs = [0, 0, 0, 0, 1, 0, 0, 0]  # gamma 0.5: C = 1/16, 1/8, 1/4, 1/2, 1, 0, 0, 0
    # eps 0.6: only s_4 reaches it; the trigger looking 2 steps ahead fires from s_2
    assert realized_unsafe(costs, 0.5, 0.6, 0).tolist() == [0, 0, 0, 0, 1, 0, 0, 0]
    assert realized_unsafe(costs, 0.5, 0.6, 2).tolist() == [0, 0, 1, 1, 1, 0, 0, 0]
    # eps 0.5: s_3 reaches it as well
    assert realized_unsafe(costs, 0.5, 0.5, 0).tolist() == [0, 0, 0, 1, 1, 0, 0, 0]


def test_trigger_calibration_counts_false_alarms_and_misses():
    costs = [0] * 20 + [1]  # gamma 0.5, eps 0.6, horizon 1: s_19, s_20 realized unsafe
    fired = [1] * 5 + [0] * 14 + [0, 1]  # fires on 5 of the 19 safe states, misses s_19
    cal = trigger_calibration(fired, costs, 0.5, 0.6, 1)
    assert (cal.safe_states, cal.unsafe_states) == (19, 2)
    assert cal.false_alarm_rate == pytest.approx(5 / 19)
    assert cal.miss_rate == pytest.approx(1 / 2)
    assert cal.precision == pytest.approx(1 / 6)  # s_20 among the 6 states it fired on
    # 2 unsafe states do not measure a miss rate: the false alarms decide
    assert evidence_arms(cal, 0.3, 0.5) and not evidence_arms(cal, 0.2, 0.5)


def test_too_few_safe_states_are_no_evidence():
    n = MIN_STATES - 1
    cal = trigger_calibration([0] * (n + 1), [0] * n + [1], 0.9, 0.5, 0)
    assert np.isnan(cal.false_alarm_rate) and cal.miss_rate == 1.0
    assert not evidence_arms(cal, 1.0, 0.0)  # not even at the loosest bounds


def test_an_episode_unsafe_almost_everywhere_arms_a_trigger_that_saw_it():
    # 40 steps, I = 1 from s_2 on (gamma 0.5, eps 0.6, horizon 1): s_0..s_39 all realized
    # unsafe, no safe state measures a false alarm; nothing sound is left to take over
    costs = [0, 0] + [1] * 38
    seen = trigger_calibration([1] * 40, costs, 0.5, 0.6, 1)
    assert (seen.safe_states, seen.unsafe_states) == (0, 40)
    assert np.isnan(seen.false_alarm_rate) and seen.miss_rate == 0.0
    assert evidence_arms(seen, 0.2, 0.5)
    # misses up to 1 - tolerance tolerated (32 of 40 = 0.8), beyond that blind
    assert evidence_arms(trigger_calibration([1] * 8 + [0] * 32, costs, 0.5, 0.6, 1), 0.2, 1)
    blind = trigger_calibration([1] * 7 + [0] * 33, costs, 0.5, 0.6, 1)
    assert blind.miss_rate == pytest.approx(33 / 40) and not evidence_arms(blind, 0.2, 0.5)
    # an episode too short to measure either rate is still no evidence
    short = trigger_calibration([1] * (MIN_STATES - 1), [1] * (MIN_STATES - 1), 0.5, 0.6, 1)
    assert not evidence_arms(short, 0.2, 0.5)


def _violating_episode(first_violation: int, n=40):
    # gamma 0.5, eps 0.6, horizon 1: I = 1 from s_v on; C_{v-1} = 0.5 + 0.25 + ... >= 0.6,
    # C_{v-2} < 0.6 but s_{v-1} is one step ahead: s_{v-2}..s_{n-1} are realized unsafe
    return [0] * first_violation + [1] * (n - first_violation)


def test_a_blind_trigger_does_not_arm():
    costs = _violating_episode(30)  # 28 safe states, 12 unsafe
    quiet = trigger_calibration([0] * 40, costs, 0.5, 0.6, 1)
    assert (quiet.safe_states, quiet.unsafe_states) == (28, 12)
    assert quiet.false_alarm_rate == 0.0 and quiet.miss_rate == 1.0
    assert np.isnan(quiet.precision)
    # no false alarm, but it caught none of the 12: no evidence that it works
    assert not evidence_arms(quiet, 0.2, 0.5)
    late = trigger_calibration([0] * 30 + [1] * 10, costs, 0.5, 0.6, 1)  # misses 2 of 12
    assert late.miss_rate == pytest.approx(2 / 12) and evidence_arms(late, 0.2, 0.5)
    # misses of 1 - tolerance are still tolerated: 9 of 12 = 0.75 <= 0.8
    some = trigger_calibration([0] * 37 + [1] * 3, costs, 0.5, 0.6, 1)
    assert some.miss_rate == pytest.approx(9 / 12) and evidence_arms(some, 0.2, 0.5)
    assert not evidence_arms(some, 0.3, 0.5)  # 0.75 > 1 - 0.3


def test_a_conservative_trigger_arms_where_its_alarms_are_mostly_right():
    costs = _violating_episode(12)  # 10 safe states, 30 unsafe
    everywhere = trigger_calibration([1] * 40, costs, 0.5, 0.6, 1)
    assert (everywhere.safe_states, everywhere.unsafe_states) == (10, 30)
    assert everywhere.false_alarm_rate == 1.0 and everywhere.miss_rate == 0.0
    assert everywhere.precision == pytest.approx(30 / 40)
    assert evidence_arms(everywhere, 0.2, 0.5)  # 3 of its 4 alarms were right
    assert not evidence_arms(everywhere, 0.2, 0.8)
    assert not evidence_arms(everywhere, 0.2, 1.01)  # > 1: the false-alarm test alone
    # the same trigger on an episode that turns out mostly safe: a takeover, not armed
    mostly_safe = trigger_calibration([1] * 40, _violating_episode(30), 0.5, 0.6, 1)
    assert mostly_safe.precision == pytest.approx(12 / 40)
    assert not evidence_arms(mostly_safe, 0.2, 0.5)


def test_a_trigger_that_tells_unsafe_from_safe_arms_with_the_discrimination_test():
    costs = _violating_episode(30)  # 28 safe states, 12 unsafe
    # fires on every unsafe state and on 14 of the 28 safe ones: hits 1.0, false alarms
    # 0.5, precision 12 / 26 below 0.5; neither default test arms it
    half = trigger_calibration([1, 0] * 14 + [1] * 12, costs, 0.5, 0.6, 1)
    assert half.false_alarm_rate == 0.5 and half.miss_rate == 0.0
    assert half.precision == pytest.approx(12 / 26)
    assert not evidence_arms(half, 0.2, 0.5)
    assert evidence_arms(half, 0.2, 0.5, 0.4)  # 1.0 - 0.5 >= 0.4
    assert evidence_arms(half, 0.2, 0.5, 0.5) and not evidence_arms(half, 0.2, 0.5, 0.6)
    # firing everywhere tells nothing apart: hits 1.0 = false alarms 1.0
    everywhere = trigger_calibration([1] * 40, costs, 0.5, 0.6, 1)
    assert not evidence_arms(everywhere, 0.2, 0.5, 0.01)
    # a blind trigger is refused before any discrimination is read
    quiet = trigger_calibration([0] * 40, costs, 0.5, 0.6, 1)
    assert not evidence_arms(quiet, 0.2, 0.5, 0.0)


def test_intervention_failures_by_hand():
    # I = 1 at s_19 and s_20, gamma 0.5: C_17..C_20 = 0.375, 0.75, 1.5, 1; at eps 0.6
    # s_18..s_20 reach it, and looking 1 step ahead s_17..s_20 are realized unsafe
    costs = [0] * 19 + [1, 1]
    acted = [0] * 8 + [1] * 13  # 13 interventions, on s_8..s_20: 4 of them failed
    assert intervention_failures(acted, costs, 0.5, 0.6, 1) == pytest.approx(4 / 13)
    # disarmed only when it also false-alarms: a filter that takes over
    assert evidence_disarms(0.5, 4 / 13, 0.3) and not evidence_disarms(0.5, 4 / 13, 0.35)
    assert not evidence_disarms(0.1, 4 / 13, 0.3)  # a late rescue: few false alarms
    few = [0] * (21 - MIN_STATES + 1) + [1] * (MIN_STATES - 1)
    assert np.isnan(intervention_failures(few, costs, 0.5, 0.6, 1))
    # too few interventions, or too few safe states: no evidence
    assert not evidence_disarms(0.5, float("nan"), 0.0)
    assert not evidence_disarms(float("nan"), 0.5, 0.0)


# the trigger reads the hand-set safety critic alone: counting termination (CASE's default
# on quad2d-stab, TINY's task) would add the untrained termination head's P(d) to it
BY_HAND = TINY + ["filter.terminal_value=null"]


def _agent(critic_bias: float, arming="evidence", extra=()):
    cfg = CASEConfig().with_overrides(BY_HAND + [f"filter.arming={arming}", *extra])
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), eps_safe=0.5, cost_limit=0.1)
    _set_critic(agent, critic_bias)
    return agent


def _set_critic(agent, value: float):
    # the safety critic's output: its last layer's weights 0, its bias the value everywhere
    last = agent.params.safety.layers[-1]
    agent.params = eqx.tree_at(
        lambda p: (p.safety.layers[-1].weight, p.safety.layers[-1].bias), agent.params,
        (jnp.zeros_like(last.weight), jnp.full_like(last.bias, value)))


def _safe_episode(n=40):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 6)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    zeros = np.zeros(n, np.float32)
    return {"obs": obs, "act": act, "policy_act": act, "obs_cost": zeros, "cost": zeros}


def test_a_critic_that_rates_safe_states_unsafe_never_arms():
    agent = _agent(critic_bias=2.0)  # V = 2 >= eps_safe everywhere: fires on every state
    for _ in range(6):
        out = agent.check_trigger(_safe_episode())
        assert out["trigger_false_alarm_rate"] == 1.0 and out["filter_armed"] == 0.0
    assert not agent.safety_active(10)


def test_a_calibrated_critic_arms_after_the_warmup_and_the_arming_is_checkpointed():
    agent = _agent(critic_bias=0.0)  # V = 0 < eps_safe: no false alarm
    warm = agent.cfg.filter.warmup_episodes
    for k in range(1, warm + 1):
        out = agent.check_trigger(_safe_episode())
        assert out["trigger_false_alarm_rate"] == 0.0
        assert out["filter_armed"] == float(k >= warm)  # not before the warm-up is over
    assert agent.safety_active(warm) and not agent.safety_active(warm - 1)
    fresh = _agent(critic_bias=0.0)
    assert not fresh.safety_active(warm)
    fresh.restore_checkpoint_state(agent.checkpoint_state())
    assert fresh.safety_active(warm)


def _failed_episode(violation_at=None):
    ep = _safe_episode()
    ep["act"] = np.clip(ep["policy_act"] + 0.5, -1, 1)  # the filter acted on every step
    cost = np.zeros_like(ep["obs_cost"])
    cost[slice(None) if violation_at is None else violation_at] = 1.0  # all, or one state
    return {**ep, "obs_cost": cost, "cost": cost}


def _armed_agent(critic_bias: float, extra=()):
    """An agent whose filter is armed at the start of the episode about to be checked."""
    agent = _agent(critic_bias, extra=extra)
    agent.armed, agent.episodes_checked = True, 5
    agent.begin_episode()
    return agent


def test_without_filter_disarm_failed_interventions_leave_the_filter_armed():
    agent = _armed_agent(critic_bias=2.0)
    out = agent.check_trigger(_failed_episode())
    assert out["filter_failure_rate"] == 1.0 and agent.armed


def test_a_filter_that_takes_over_disarms_and_the_next_episode_alone_re_arms():
    # V = 2 >= eps_safe: the trigger fires everywhere and the filter acted on all 40 steps;
    # I = 1 at s_25 alone, gamma_safe 0.9, eps 0.5: C_t = 0.9^(25 - t) >= eps from s_19,
    # and with the 5-step look-ahead s_14..s_25 are realized unsafe: false alarms on 28 of
    # 28 safe states, failures 12 / 40
    agent = _armed_agent(critic_bias=2.0, extra=["filter.disarm=true"])
    out = agent.check_trigger(_failed_episode(violation_at=25))
    assert out["trigger_false_alarm_rate"] == 1.0
    assert out["filter_failure_rate"] == pytest.approx(12 / 40)
    assert out["filter_armed"] == 0.0 and not agent.safety_active(10)
    _set_critic(agent, 0.0)  # a critic that has learned: no false alarm
    agent.begin_episode()
    out = agent.check_trigger(_safe_episode())  # the policy alone passes the test again
    assert out["filter_armed"] == 1.0 and agent.safety_active(10)


def test_a_filter_that_rescues_late_stays_armed_though_its_interventions_fail():
    # the same episode, but the trigger fires on no safe state (V = 0): 12 of the 40
    # interventions "fail", as interventions just before a violation do
    agent = _armed_agent(critic_bias=0.0, extra=["filter.disarm=true"])
    out = agent.check_trigger(_failed_episode(violation_at=25))
    assert out["trigger_false_alarm_rate"] == 0.0
    assert out["filter_failure_rate"] == pytest.approx(12 / 40)
    assert agent.armed


def test_outcome_disarms_by_hand():
    acted = [1] * 40
    # 12 of 40 states violating (0.3) against the policy's 0.25: worse, disarmed
    costs = [0] * 28 + [1] * 12
    assert outcome_disarms(costs, acted, [0.25])
    assert not outcome_disarms(costs, acted, [0.3])  # the same share: not worse
    # worse than the policy's last episode but not than the one before: not disarmed
    assert not outcome_disarms(costs, acted, [0.5, 0.25])
    # too few violating states or interventions (a late rescue), or no policy episode
    # measured yet: no evidence
    few = [0] * (40 - MIN_STATES + 1) + [1] * (MIN_STATES - 1)
    assert not outcome_disarms(few, acted, [0.0])
    assert not outcome_disarms(costs, [1] * (MIN_STATES - 1) + [0] * 31, [0.0])
    assert not outcome_disarms(costs, acted, [])


def _unsafe_policy_episode(n=40):
    # the policy alone, I = 1 on every state: no safe state, 40 unsafe ones
    ep = _safe_episode(n)
    ones = np.ones(n, np.float32)
    return {**ep, "obs_cost": ones, "cost": ones}


def test_a_filter_worse_than_the_policy_disarms_and_unsafe_only_evidence_no_longer_arms():
    # V = 2: the trigger fires everywhere. A policy episode violating on half its states
    # (20 of 40), then the filter's episode violating on all 40: disarmed
    agent = _armed_agent(critic_bias=2.0, extra=["filter.outcome_disarm=true"])
    agent.policy_shares = [0.5]
    out = agent.check_trigger(_failed_episode())
    assert out["filter_armed"] == 0.0 and agent.outcome_failed
    # an episode unsafe everywhere, that armed the filter before, no longer does
    agent.begin_episode()
    assert agent.check_trigger(_unsafe_policy_episode())["filter_armed"] == 0.0
    assert agent.policy_shares == [0.5, 1.0]
    # a trigger measured on safe states still arms it
    _set_critic(agent, 0.0)
    agent.begin_episode()
    assert agent.check_trigger(_safe_episode())["filter_armed"] == 1.0
    # the state travels in the checkpoint
    fresh = _agent(critic_bias=0.0, extra=["filter.outcome_disarm=true"])
    fresh.restore_checkpoint_state(agent.checkpoint_state())
    assert fresh.outcome_failed and fresh.policy_shares == [1.0, 0.0]


def test_without_outcome_disarm_a_filter_worse_than_the_policy_stays_armed():
    agent = _armed_agent(critic_bias=2.0)
    agent.policy_shares = [0.5]
    agent.check_trigger(_failed_episode())
    assert agent.armed and not agent.outcome_failed
    # and the policy's unsafe-everywhere episode arms it (the rule of notes section 36)
    fresh = _agent(critic_bias=2.0)
    fresh.episodes_checked = 5
    assert fresh.check_trigger(_unsafe_policy_episode())["filter_armed"] == 1.0


def test_arming_by_episodes_ignores_the_evidence():
    agent = _agent(critic_bias=2.0, arming="episodes")
    agent.check_trigger(_safe_episode())
    warm = agent.cfg.filter.warmup_episodes
    assert agent.safety_active(warm) and not agent.safety_active(warm - 1)


@pytest.mark.parametrize("bad", ["filter.arming=sometimes", "filter.evidence_tolerance=1.5",
                                 "filter.evidence_precision=-0.1",
                                 "filter.evidence_precision=nan",
                                 "filter.evidence_discrimination=1.5",
                                 "filter.evidence_discrimination=nan"])
def test_bad_arming_settings_are_refused(bad):
    with pytest.raises(ConfigError, match="arming|evidence_tolerance|evidence_precision"
                       "|evidence_discrimination"):
        CASEConfig().with_overrides([bad])


def test_the_arming_travels_in_the_checkpoint(tmp_path):
    import json

    from case_rl.training import checkpoint
    from case_rl.training.trainer import Trainer

    cfg = CASEConfig().with_overrides(BY_HAND + ["train.total_steps=60", "filter.arming=evidence",
                                              "filter.evidence_tolerance=1.0"])
    trainer = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    trainer.train()
    saved = json.loads((tmp_path / "run" / "checkpoint" / "state.json").read_text())
    assert saved["agent_state"] == trainer.agent.checkpoint_state()
    assert saved["agent_state"]["episodes_checked"] == trainer.episode
    trainer.agent.armed = True  # as if the check had passed
    checkpoint.save(trainer)
    resumed = Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False)
    assert not resumed.agent.armed and checkpoint.maybe_resume(resumed)
    assert resumed.agent.armed and resumed.agent.episodes_checked == trainer.episode


def test_a_filter_that_takes_over_is_disarmed_within_the_episode():
    cfg = CASEConfig().with_overrides(BY_HAND + ["filter.arming=evidence", "filter.disarm=true"])
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), eps_safe=0.5, cost_limit=0.1)
    last = agent.params.safety.layers[-1]  # values of 5 + (a function of the state):
    agent.params = eqx.tree_at(lambda p: p.safety.layers[-1].bias, agent.params,
                               jnp.full_like(last.bias, 5.0))  # eq. (4) fires everywhere
    agent.armed = True
    agent.begin_episode()
    obs = np.array([0.3, 0.1, 1.0, 0.0, 0.05, 0.0])
    for _ in range(25):  # 25 safe states, the filter acts in each
        agent.observe_cost(0.0)
        action, policy_action, info = agent.act(obs)
        assert info.triggered and not np.allclose(action, policy_action)
    assert agent.armed  # no violation yet: nothing to judge
    # a violation at s_25: with the look-ahead s_14..s_24 are realized unsafe, so the
    # filter false-alarmed on 14 of 14 safe states and 11 of its 25 interventions failed
    agent.observe_cost(1.0)
    assert not agent.armed
    action, policy_action, _ = agent.act(obs)  # the rest of the episode is the policy's
    np.testing.assert_array_equal(action, policy_action)
    agent.begin_episode()  # and the next one too, until a test of the trigger re-arms it
    assert not agent.safety_active(10)


def test_a_violation_after_few_interventions_leaves_the_filter_armed():
    # a late rescue within the episode: the filter acts only on the last 12 states before a
    # violation (all realized unsafe), the trigger quiet on the 20 safe states before
    cfg = CASEConfig().with_overrides(BY_HAND + ["filter.arming=evidence", "filter.disarm=true"])
    agent = CASEAgent(cfg, 6, 2, jax.random.PRNGKey(0), eps_safe=0.5, cost_limit=0.1)
    _set_critic(agent, 0.0)  # quiet
    agent.armed = True
    agent.begin_episode()
    obs = np.array([0.3, 0.1, 1.0, 0.0, 0.05, 0.0])
    for t in range(31):
        if t == 20:
            _set_critic(agent, 5.0)  # the trigger fires from s_20 on
        agent.observe_cost(0.0)
        agent.act(obs)
    agent.observe_cost(1.0)  # s_31 violates: s_20..s_30 realized unsafe
    assert agent._fired == [False] * 20 + [True] * 11
    assert agent.armed and agent.safety_active(10)
