"""When the safety filter may act: after ``filter.warmup_episodes`` episodes (fixed), or
once its trigger, eq. (4), has been seen to agree with what happened (``filter.arming=
evidence``; not in the paper).

Why: the filter replaces the policy wherever eq. (4) fires, and eq. (5)'s plans descend
the safety critic's gradient. A young critic that rates the policy's own safe states as
unsafe makes the filter take over whole episodes with plans that lead where neither the
model nor the critic has data (quad2d-stab: a policy safe alone on 229 of 242 steps,
replaced on every step, violated on 78 of 95; docs/notes/defaults-across-tasks.md).

The evidence is the episode the policy explored alone: at each real state s_t the trigger
is evaluated as the filter would have evaluated it (the policy's action, the current
model and critic), and compared with the realized safety value, the discounted sum of
the costs that followed, C_t = sum_k gamma_safe^k I(s_{t+k}). A state is *realized
unsafe* when C reaches eps_safe at s_t or within the filter's look-ahead (the trigger
looks H_filter steps ahead). With the critic and model that explored the episode (before
they learn from it: out of sample, as in the next episode) three rates are measured:
the *false-alarm rate*, the share of realized-safe states on which the trigger fires;
the *miss rate*, the share of realized-unsafe states on which it does not; and its
*precision*, the share of the states it fires on that turn out unsafe. The filter is
armed (not before ``filter.warmup_episodes``) at the first such episode on which

- its false alarms are measured (at least MIN_STATES safe states) and the trigger is
  not blind: where the episode has at least MIN_STATES unsafe states, it misses at most
  1 - ``filter.evidence_tolerance`` of them. A quiet trigger on a violating episode
  raises no false alarm and catches nothing (quad2d-stab seed 1: false alarms 0.0,
  misses 1.0, then a takeover; notes section 28);
- and either it false-alarms on at most ``filter.evidence_tolerance`` of the safe states,
  or at least ``filter.evidence_precision`` of its alarms were right. Why the second:
  where the policy alone violates on most of its steps, a conservative trigger fires on
  many safe states and still mostly where it should (cartpole seed 0, episodes 2-3:
  false alarms 0.47-0.67, misses 0.17-0.18, precision 0.56-0.87; armed, its filter cut
  the violations from 3 376 to 2 131), while a trigger that would take over a sound
  policy fires mostly on safe states (quad2d-stab seed 0, episode 4: 9 violations in 195
  steps, false alarms 1.0, precision 0.19; notes section 32).

An episode with fewer than MIN_STATES realized-safe states measures no false alarm; it
arms the filter where it has at least MIN_STATES unsafe states and the trigger is not
blind to them. Why: a policy that is unsafe almost everywhere leaves no sound behaviour
for a false alarm to take over, and waiting for safe states there leaves the filter off
for good: rwrl-quadruped seed 0 violated on 98-99 % of the steps of episodes 3-6 while its
trigger fired on every unsafe state (misses 0.0, precision 1.0), and the filter never
armed (notes section 36).

With ``filter.evidence_discrimination`` (0.2 by default; null switches it off) the filter
also arms where, both measured, the trigger's hit rate (1 - miss rate) exceeds its
false-alarm rate by at least that much: an alarm then says more about the state than the
base rate, even where the unsafe states are too few for precision to reach
``filter.evidence_precision``. Why: rwrl-cartpole seed 1's episode 6 (hits 1.0, false
alarms 0.6, precision 0.39) left the filter off one episode longer; armed there, it cut
episodes 7-8 from 460 violations to 219 (notes section 37).

Once it acts, what follows is the filter's doing, not the policy's, and false alarms no
longer test the critic; the filter stays armed.

With ``filter.disarm`` (off by default) an armed filter is also judged on the episodes it
explores: it is disarmed when it *takes over*, i.e. when both (a) its trigger fires on more
than ``filter.evidence_tolerance`` of the states that turn out safe (the arming test,
failed on the filter's own episode) and (b) more than that share of its interventions
fail: the state it acted in turns out realized unsafe, so the plan did not keep the
system safe. It is checked at each violation on the episode so far, and once more at its
end; a disarmed filter stays off for the rest of the episode, and the next episodes are
the policy's alone until the trigger passes its test again. Why both: a filter that acts
rarely, just before violations (a late rescue), has most of its interventions "fail"
while it false-alarms on almost no safe state; failures alone switched off walker's and
cartpole's useful filter after one episode (notes section 25), where a filter that takes
over a sound policy (quad2d-stab seed 2, episode 15) false-alarms on half the safe states
and fails on a third of its interventions. Measured (notes section 26): both rules save
that episode, and both still disarm walker's and cartpole's useful filter at episode 4,
since on a filtered episode a rescue's own triggers look false too. Hence off.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# fewer realized-safe (unsafe) states or interventions than this do not measure a
# false-alarm (miss, failure) rate
MIN_STATES = 10
# filter.outcome_disarm compares a filtered episode with the worst of the policy's last
# this many episodes alone: one is a noisy baseline (rwrl-cartpole seed 1 alone: 91 %
# of episode 3's states violating, 50 % of episode 4's; notes section 49)
POLICY_EPISODES = 2


class TriggerCalibration(NamedTuple):
    false_alarm_rate: float  # P(trigger | realized safe); nan with < MIN_STATES
    miss_rate: float  # P(no trigger | realized unsafe); nan without a realized-unsafe state
    precision: float  # P(realized unsafe | trigger); nan where the trigger never fired
    safe_states: int
    unsafe_states: int


def realized_safety_values(state_costs, gamma: float) -> np.ndarray:
    """C_t = sum_{k >= 0} gamma^k I(s_{t+k}) over the rest of the episode (truncated at
    its end): the quantity the safety critic estimates, eq. (2)'s cost part."""
    c = np.asarray(state_costs, np.float64)
    out = np.zeros(len(c) + 1)
    for t in range(len(c) - 1, -1, -1):
        out[t] = c[t] + gamma * out[t + 1]
    return out[:-1]


def realized_unsafe(state_costs, gamma: float, eps_safe: float, horizon: int) -> np.ndarray:
    """Whether C reaches eps_safe at s_t or at any of s_{t+1}..s_{t+horizon}."""
    reach = realized_safety_values(state_costs, gamma) >= eps_safe
    n = len(reach)
    return np.array([reach[t:min(t + horizon + 1, n)].any() for t in range(n)], bool)


def trigger_calibration(triggered, state_costs, gamma: float, eps_safe: float,
                        horizon: int) -> TriggerCalibration:
    """The trigger's false alarms and misses on one episode (or an episode so far:
    ``state_costs`` may run past ``triggered``, to the state just reached)."""
    fired = np.asarray(triggered, bool)
    unsafe = realized_unsafe(state_costs, gamma, eps_safe, horizon)[:len(fired)]
    n_safe, n_unsafe = int((~unsafe).sum()), int(unsafe.sum())
    fa = float((fired & ~unsafe).sum() / n_safe) if n_safe >= MIN_STATES else float("nan")
    miss = float((~fired & unsafe).sum() / n_unsafe) if n_unsafe else float("nan")
    n_fired = int(fired.sum())
    precision = float((fired & unsafe).sum() / n_fired) if n_fired else float("nan")
    return TriggerCalibration(fa, miss, precision, n_safe, n_unsafe)


def evidence_arms(calibration: TriggerCalibration, tolerance: float,
                  precision: float, discrimination: float | None = None,
                  unsafe_only_arms: bool = True) -> bool:
    """Arm on a measured false-alarm rate, a trigger that is not blind to the episode's
    unsafe states, and false alarms within the bound or alarms mostly right (the module's
    docstring). An episode with too few safe states arms only on enough unsafe states
    that the trigger saw (nothing sound left for it to take over), and not at all with
    ``unsafe_only_arms`` False (after that evidence once armed a filter that did worse
    than the policy, :func:`outcome_disarms`); too few of either is no evidence. With
    ``discrimination``, a trigger whose hit rate exceeds its false-alarm rate by that
    much also arms (both measured)."""
    cal = calibration
    seen = cal.unsafe_states >= MIN_STATES
    if seen and cal.miss_rate > 1.0 - tolerance:
        return False  # blind: quiet where it should have fired
    if cal.safe_states < MIN_STATES:
        return seen and unsafe_only_arms
    if cal.false_alarm_rate <= tolerance or cal.precision >= precision:
        return True
    return bool(discrimination is not None and seen
                and (1.0 - cal.miss_rate) - cal.false_alarm_rate >= discrimination)


def intervention_failures(acted, state_costs, gamma: float, eps_safe: float,
                          horizon: int) -> float:
    """Share of the filter's interventions (steps whose applied action was not the
    policy's) at states that turn out realized unsafe; nan with < MIN_STATES.
    ``state_costs`` may run past ``acted`` (an episode so far: the state just reached)."""
    acted = np.asarray(acted, bool)
    if acted.sum() < MIN_STATES:
        return float("nan")
    unsafe = realized_unsafe(state_costs, gamma, eps_safe, horizon)[:len(acted)]
    return float((acted & unsafe).sum() / acted.sum())


def evidence_disarms(false_alarm_rate: float, failure_rate: float, tolerance: float) -> bool:
    """Disarm a filter that takes over: measured false-alarm and failure rates both above
    the bound (nan, too few safe states or interventions: no evidence, stays armed)."""
    return bool(false_alarm_rate > tolerance and failure_rate > tolerance)  # nan -> False


def violation_share(state_costs) -> float:
    """The share of an episode's states that violate (0 for an empty episode)."""
    costs = np.asarray(state_costs, np.float64)
    return float((costs > 0).mean()) if costs.size else 0.0


def outcome_disarms(state_costs, acted, policy_shares) -> bool:
    """``filter.outcome_disarm``: an armed filter whose episode violated on a larger share
    of its states than each of the policy's last POLICY_EPISODES episodes alone
    (``policy_shares``), with at least MIN_STATES interventions and MIN_STATES violating
    states, did worse than the policy it replaced. Why: where every state is realized
    unsafe the arming check has no false alarm to measure, and a young critic's plans then
    crash what the policy alone keeps flying (quad2d-stab seed 0: 93 % of the states
    violating under the filter, 3.5 % for the policy alone, same parameters;
    docs/notes/defaults-across-tasks.md, section 49). Too few interventions or violations
    (a late rescue), or no policy episode yet: no evidence."""
    costs, acted = np.asarray(state_costs, np.float64), np.asarray(acted, bool)
    if acted.sum() < MIN_STATES or (costs > 0).sum() < MIN_STATES or not policy_shares:
        return False
    return violation_share(costs) > max(policy_shares)


def padded_episode(transitions: dict, keys) -> tuple[list[np.ndarray], np.ndarray]:
    """The episode's ``keys`` padded with zero rows to a multiple of 256, and the weights
    (1 on real rows): one compiled shape for every episode of up to 256 steps (1 024 for
    the 1 000-step tasks), however early an episode ends."""
    n = len(transitions[keys[0]])
    size = 256 * -(-n // 256)
    rows = [np.concatenate([transitions[k], np.zeros((size - n,) + transitions[k].shape[1:],
                                                     transitions[k].dtype)]) for k in keys]
    return rows, (np.arange(size) < n).astype(np.float32)
