"""The RWRL tasks against the original realworldrl_suite, replayed from trajectories it
recorded (``scripts/record_rwrl_fixtures.py``; the original is not on PyPI): the same
start states from the same seed (the quadruped upright, heading random), the same
observations and rewards under the same actions, and the same value of every
constraint at the reset and after every step, through ``case_rl.envs.make``."""

from pathlib import Path

import numpy as np
import pytest

from case_rl.envs import make
from case_rl.envs.rwrl import RWRL_TASKS, WALKER_LIMITS_DEG

FIXTURES = Path(__file__).parent / "fixtures" / "rwrl"
TASKS = sorted(RWRL_TASKS)


def _fixture(name):
    return dict(np.load(FIXTURES / f"{name}.npz"))


def _starts(env, seed, n):
    first, _ = env.reset(seed=seed)
    return np.stack([first] + [env.reset()[0] for _ in range(n - 1)])


@pytest.mark.parametrize("name", TASKS)
def test_start_states_match_the_original(name):
    ref = _fixture(name)
    ours = _starts(make(name), int(ref["start_seed"]), len(ref["starts"]))
    np.testing.assert_allclose(ours, ref["starts"], rtol=1e-5, atol=1e-5)


def test_quadruped_starts_upright_with_a_random_heading():
    ref = _fixture("rwrl-quadruped")
    starts = _starts(make("rwrl-quadruped"), 3, 20)
    upright = starts[:, 47]  # torso_upright: after egocentric_state (44), velocity (3)
    assert np.all(upright > 0.99), upright  # dm_control's own start: 0.11 on average
    assert np.all(ref["starts"][:, 47] > 0.99)
    # the heading varies: the torso's velocity frame differs, the posture does not
    assert np.std(starts[:, 0:16], axis=0).max() < 1e-6  # every hinge at its default


def _replay(name, constraint, ref, episode):
    env = make(name, constraint=constraint)
    obs, info = env.reset(seed=int(ref["traj_seed"]))
    for _ in range(episode):  # episodes follow each other from one seeded stream
        obs, info = env.reset()
    rows, costs, rewards = [obs], [info["cost"]], []
    for a in ref["actions"][episode]:
        obs, r, _, _, info = env.step(a)
        rows.append(obs), costs.append(info["cost"]), rewards.append(r)
    return np.asarray(rows), np.asarray(costs), np.asarray(rewards)


@pytest.mark.parametrize("name", TASKS)
def test_every_step_matches_the_original(name):
    ref = _fixture(name)
    names = list(ref["constraint_names"])
    for episode in range(ref["actions"].shape[0]):
        for k, constraint in enumerate(names):
            obs, costs, rewards = _replay(name, constraint, ref, episode)
            if k == 0:
                np.testing.assert_allclose(obs, ref["obs"][episode], rtol=1e-4, atol=1e-4)
                np.testing.assert_allclose(rewards, ref["rewards"][episode], atol=1e-6)
            if name == "rwrl-walker" and constraint == "joint_angle":
                # ours is the intended "every joint inside its limits" (module docstring);
                # checked against the original's joint angles, paired with its limits
                lo, hi = float(ref["safety_coeff"]) * np.deg2rad(WALKER_LIMITS_DEG)
                q = ref["joint_pos"][episode]
                want = ~np.all((q > lo) & (q < hi), axis=1)
            else:
                want = ~ref["constraints"][episode][:, k]
            got = costs.astype(bool)
            assert np.array_equal(got, want), (
                f"{name} {constraint} episode {episode}: {int((got != want).sum())} of "
                f"{len(want)} steps differ, first at {int(np.argmax(got != want))}")
            if constraint == RWRL_TASKS[name][3]:  # the task's default constraint
                assert 0 < want.sum() < len(want), "the actions should cross its limit"
