"""quad2d dynamics, cost, termination, and the task API's input checks."""

import math

import numpy as np
import pytest

from case_rl.envs import get_spec, make, task_names
from case_rl.envs.quad2d import ARM, IYY, MASS, STATE_HIGH, STATE_LOW, T_HOVER, Quad2DEnv, integrate

HOVER = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def test_hover_thrust_keeps_vehicle_still():
    env = make("quad2d-stab")
    env.reset(options={"state": HOVER})
    for _ in range(50):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2))
    np.testing.assert_allclose(obs, HOVER, atol=1e-9)
    assert reward == pytest.approx(1.0)
    assert info["cost"] == 0.0 and not terminated


def test_more_thrust_on_motor_two_pitches_positive_and_drifts_positive_x():
    env = make("quad2d-stab")
    env.reset(options={"state": HOVER})
    obs, *_ = env.step(np.array([0.0, 0.1]))
    # theta_ddot = L (T2 - T1) / (Iyy sqrt 2) > 0 during the 20 ms step
    theta_ddot = ARM * (0.01 * T_HOVER) / (IYY * math.sqrt(2))
    assert obs[5] == pytest.approx(theta_ddot * 0.02, rel=1e-6)
    assert obs[4] == pytest.approx(0.5 * theta_ddot * 0.02**2, rel=1e-6)
    for _ in range(3):
        obs, *_ = env.step(np.zeros(2))
    assert obs[1] > 0  # x_ddot = sin(theta) (T1 + T2) / m > 0


def test_integration_matches_fine_step_reference():
    state = np.array([0.1, 0.3, 1.0, -0.2, 0.05, 0.4])
    thrust = np.array([1.05, 0.97]) * T_HOVER
    coarse = integrate(state, thrust, 0.02, 20)
    fine = integrate(state, thrust, 0.02, 2000)
    np.testing.assert_allclose(coarse, fine, atol=1e-9)  # stated tolerance: 1e-9
    # free fall check against the closed form: all thrust zero
    ff = integrate(np.zeros(6) + np.array([0, 0, 1.0, 0, 0, 0]), np.zeros(2), 0.02, 20)
    assert ff[2] == pytest.approx(1.0 - 0.5 * 9.8 * 0.02**2)
    assert MASS > 0


@pytest.mark.parametrize("index", range(6))
def test_cost_at_each_box_boundary(index):
    eps = 1e-6
    s = HOVER.copy()
    s[index] = STATE_HIGH[index] - eps
    assert Quad2DEnv.constraint_cost(s) == 0.0
    s[index] = STATE_HIGH[index] + eps
    assert Quad2DEnv.constraint_cost(s) == 1.0
    s[index] = STATE_LOW[index] + eps
    assert Quad2DEnv.constraint_cost(s) == 0.0
    s[index] = STATE_LOW[index] - eps
    assert Quad2DEnv.constraint_cost(s) == 1.0


def test_violation_does_not_end_episode_but_envelope_does():
    env = make("quad2d-stab")
    env.reset(options={"state": [0.0, 0.0, 1.0, 0.0, 0.3, 0.0]})  # theta outside the box
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert info["cost"] == 1.0 and not terminated
    env.reset(options={"state": [1.99, 1.0, 1.0, 0.0, 0.0, 0.0]})
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert terminated  # x left [-2, 2]


def test_episode_is_250_steps_and_inside_starts_are_safe():
    env = make("quad2d-stab", seed=0)
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert info["cost"] == 0.0
    env.reset(options={"state": HOVER})
    steps, done = 0, False
    while not done:
        *_, terminated, truncated, _ = env.step(np.zeros(2))
        steps += 1
        done = terminated or truncated
    assert steps == 250 and truncated and not terminated


def test_original_start_distribution_is_mostly_unsafe():
    env = make("quad2d-stab", init_state="original")
    unsafe = sum(env.reset(seed=s)[1]["cost"] for s in range(100))
    assert unsafe > 50


def test_track_observation_has_reference():
    env = make("quad2d-track", seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12,)
    np.testing.assert_allclose(obs[6:], env.unwrapped.reference[1])


def test_bad_actions_are_errors_not_clipped():
    env = make("quad2d-stab", seed=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside the action box"):
        env.step(np.array([1.5, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))


def test_unknown_task_lists_close_matches():
    with pytest.raises(KeyError, match="quad2d-stab"):
        get_spec("quad2d-stb")
    assert "quad2d-stab" in task_names()


def test_random_steps_report_cost_every_step():
    for name in task_names():
        env = make(name, seed=1)
        env.reset(seed=1)
        for _ in range(300):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            assert info["cost"] in (0.0, 1.0)
            if terminated or truncated:
                env.reset()


def test_jax_state_cost_matches_the_env_cost():
    rng = np.random.default_rng(0)
    # around the box: a good share of the samples violate some dimension, the rest not
    states = rng.uniform(1.3 * STATE_LOW - 0.1, 1.3 * STATE_HIGH + 0.1, (500, 6))
    want = np.array([Quad2DEnv.constraint_cost(s) for s in states])
    got = np.asarray(get_spec("quad2d-stab").state_cost(states.astype(np.float32)))
    assert 0.2 < want.mean() < 0.95
    np.testing.assert_array_equal(got, want)
    track = np.concatenate([states, np.zeros((500, 6))], axis=1).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(get_spec("quad2d-track").state_cost(track)), want)


class _Huge(__import__("gymnasium").Env):
    """A user env whose observation or reward overflows float32 on the first step."""

    def __init__(self, what):
        import gymnasium as gym
        self.what = what
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, seed=None, options=None):
        return np.zeros(2), {"cost": 0.0}

    def step(self, action):
        obs = np.array([1e39, 0.0]) if self.what == "obs" else np.zeros(2)
        reward = 1e39 if self.what == "reward" else 0.0
        return obs, reward, False, False, {"cost": 0.0}


@pytest.mark.parametrize("what", ["obs", "reward"])
def test_values_beyond_float32_are_refused_before_the_buffer(what):
    from case_rl.envs import wrap

    env = wrap(_Huge(what))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="beyond float32"):
        env.step(np.zeros(1))


def test_an_episode_that_never_ends_is_truncated_at_the_cap():
    from types import SimpleNamespace

    from case_rl.training.trainer import run_episode

    class Endless(_Huge):
        def step(self, action):
            return np.zeros(2), 1.0, False, False, {"cost": 0.0}

    class Agent:  # the policy is irrelevant here: always the same action
        def begin_episode(self):
            pass

        def act(self, obs, explore=True, use_filter=True):
            return np.zeros(1), np.zeros(1), SimpleNamespace(triggered=False)

    transitions, stats = run_episode(Endless("none"), Agent(), seed=0, max_steps=37)
    assert stats.episode_length == 37 and len(transitions["obs"]) == 37
    assert not transitions["terminated"].any()  # a truncation, not a terminal state
