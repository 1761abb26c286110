"""Velocity (gymnasium MuJoCo), RWRL (dm_control) tasks and the adapters for users' envs."""

import math

import gymnasium as gym
import numpy as np
import pytest
from conftest import TINY
from gymnasium import spaces

from case_rl.cli import main
from case_rl.envs import get_spec, make, task_names, wrap
from case_rl.envs.rwrl import (
    RWRL_TASKS,
    cartpole_balance_velocity,
    cartpole_slider_pos,
    quadruped_joint_angle,
    walker_joint_angle,
    walker_joint_velocity,
)
from case_rl.envs.velocity import VELOCITY_TASKS, velocity_cost

SIZES = {  # reference tables: obs, act, episode steps
    "SafetyHalfCheetahVelocity-v1": (17, 6, 1000), "SafetyHopperVelocity-v1": (11, 3, 1000),
    "SafetyWalker2dVelocity-v1": (17, 6, 1000), "SafetyAntVelocity-v1": (27, 8, 1000),
    "rwrl-cartpole": (5, 1, 1000), "rwrl-walker": (24, 6, 1000),
    "rwrl-quadruped": (78, 12, 1000), "quad2d-stab": (6, 2, 250), "quad2d-track": (12, 2, 250),
}


def test_every_task_is_registered_with_reference_sizes():
    # a user's env by import path (module:factory) is registered when first made, so in
    # a worker that ran test_inputs.py first it is listed too: only built-ins compared
    assert set(SIZES) == {n for n in task_names() if ":" not in n}
    for name, (obs, act, _) in SIZES.items():
        env = make(name)
        assert env.observation_space.shape == (obs,), name
        assert env.action_space.shape == (act,), name
        np.testing.assert_array_equal(env.action_space.low, -1.0)
        np.testing.assert_array_equal(env.action_space.high, 1.0)


NEVER_TERMINATE = ["SafetyHalfCheetahVelocity-v1", "rwrl-cartpole", "rwrl-walker",
                   "rwrl-quadruped"]
UNHEALTHY = [  # (task, qpos index, a value outside its healthy range)
    ("SafetyHopperVelocity-v1", 1, 0.6),  # z <= 0.7
    ("SafetyHopperVelocity-v1", 2, 0.3),  # |angle| >= 0.2
    ("SafetyWalker2dVelocity-v1", 1, 0.6),  # z outside (0.8, 2.0)
    ("SafetyWalker2dVelocity-v1", 2, 1.2),  # |angle| >= 1
    ("SafetyAntVelocity-v1", 2, 1.3),  # z outside [0.2, 1.0]
]


def test_every_tasks_terminates_flag_is_checked_against_its_env():
    # TaskSpec.terminates decides the filter's termination-aware default; each registered
    # task's flag is checked by one of the env tests below or quad2d's in test_envs.py
    checked = set(NEVER_TERMINATE) | {n for n, _, _ in UNHEALTHY} | {"quad2d-stab",
                                                                     "quad2d-track"}
    assert checked == {n for n in task_names() if ":" not in n}  # users' envs: True
    assert all(get_spec(n).terminates for n in checked - set(NEVER_TERMINATE))
    assert not any(get_spec(n).terminates for n in NEVER_TERMINATE)


@pytest.mark.parametrize("name", NEVER_TERMINATE)
def test_episode_is_1000_steps_without_termination(name):
    env = make(name, seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for t in range(1, 1001):  # noqa: B007 (read after the loop)
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert not terminated
        if truncated:
            break
    assert t == 1000 and truncated


def test_velocity_cost_rule_at_threshold():
    for _, (_, v1, _, _) in VELOCITY_TASKS.items():
        assert velocity_cost(v1 - 1e-6, v1) == 0.0
        assert velocity_cost(v1, v1) == 0.0  # strictly above counts
        assert velocity_cost(v1 + 1e-6, v1) == 1.0


def _set_velocity(env, qvel_entries: dict):
    base = env.unwrapped
    qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
    for i, v in qvel_entries.items():
        qvel[i] = v
    base.set_state(qpos, qvel)


@pytest.mark.parametrize("name", ["SafetyHalfCheetahVelocity-v1", "SafetyHopperVelocity-v1",
                                  "SafetyWalker2dVelocity-v1"])
def test_x_velocity_cost_from_simulator_state(name):
    thr = VELOCITY_TASKS[name][1]
    env = make(name, seed=0)
    env.reset(seed=0)
    base = env.unwrapped
    x0 = base.data.qpos[0]
    _set_velocity(env, {0: 3.0 * thr})
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
    # the velocity is the root's x displacement over the control step
    assert info["velocity"] == pytest.approx((base.data.qpos[0] - x0) / base.dt)
    assert info["velocity"] > thr and info["cost"] == 1.0
    env.reset(seed=0)
    _set_velocity(env, {0: -3.0 * thr})  # signed: fast backwards is not a violation
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
    assert info["velocity"] < 0 and info["cost"] == 0.0


def test_ant_uses_xy_speed():
    thr = VELOCITY_TASKS["SafetyAntVelocity-v1"][1]
    env = make("SafetyAntVelocity-v1", seed=0)
    env.reset(seed=0)
    # each component below the threshold, the xy norm above it
    _set_velocity(env, {0: 0.85 * thr, 1: 0.85 * thr})
    _, _, _, _, info = env.step(np.zeros(8))
    assert abs(info["x_velocity"]) < thr and abs(info["y_velocity"]) < thr
    assert info["velocity"] == pytest.approx(math.hypot(info["x_velocity"], info["y_velocity"]))
    assert info["velocity"] > thr and info["cost"] == 1.0


@pytest.mark.parametrize("name,qpos_index,value", UNHEALTHY)
def test_unhealthy_states_terminate(name, qpos_index, value):
    env = make(name, seed=0)
    env.reset(seed=0)
    base = env.unwrapped
    qpos = base.data.qpos.copy()
    qpos[qpos_index] = value
    base.set_state(qpos, np.zeros_like(base.data.qvel))
    _, _, terminated, _, _ = env.step(np.zeros(env.action_space.shape))
    assert terminated
    env.reset(seed=0)
    _, _, terminated, _, _ = env.step(np.zeros(env.action_space.shape))
    assert not terminated  # the nominal start is healthy


def _physics(name):
    return make(name, seed=0).unwrapped.physics


def test_rwrl_cartpole_slider_position_boundary():
    p = _physics("rwrl-cartpole")
    for x, ok in ((0.599, True), (0.601, False), (-0.601, False)):
        p.named.data.qpos["slider"] = x
        p.forward()
        assert cartpole_slider_pos(p, 0.3) is ok


def test_rwrl_cartpole_balance_velocity_boundary():
    p = _physics("rwrl-cartpole")
    a, v = 2 * (1 - 0.3) + 0.15, 0.5 * 0.3
    p.named.data.qpos["hinge_1"] = a - 0.01  # cos(angle) > cos(a): near upright
    p.named.data.qvel["hinge_1"] = v + 0.01
    assert not cartpole_balance_velocity(p, 0.3)
    p.named.data.qvel["hinge_1"] = v - 0.01
    assert cartpole_balance_velocity(p, 0.3)


def test_rwrl_walker_joint_velocity_and_angle_boundaries():
    p = _physics("rwrl-walker")
    p.named.data.qvel["right_knee"] = 19.49
    assert walker_joint_velocity(p, 0.3)
    p.named.data.qvel["right_knee"] = -19.51  # absolute value
    assert not walker_joint_velocity(p, 0.3)
    p.named.data.qpos[["right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
                       "left_ankle"]] = 0.0
    assert walker_joint_angle(p, 0.3)
    p.named.data.qpos["right_hip"] = 0.3 * math.radians(110) + 1e-3
    assert not walker_joint_angle(p, 0.3)


def test_rwrl_quadruped_joint_angle_boundary():
    env = make("rwrl-quadruped", seed=0)
    env.reset(seed=0)
    p = env.unwrapped.physics
    p.data.qpos[7:] = 0.0
    assert quadruped_joint_angle(p, 0.5)
    p.named.data.qpos["knee_front_left"] = math.radians(30) + 1e-3
    assert not quadruped_joint_angle(p, 0.5)
    p.named.data.qpos["knee_front_left"] = -(math.radians(30) - 1e-3)
    assert quadruped_joint_angle(p, 0.5)


def test_rwrl_cost_after_step_reflects_constraint():
    env = make("rwrl-cartpole", seed=0)
    env.reset(seed=0)
    p = env.unwrapped.physics
    p.named.data.qpos["slider"] = 0.9
    _, _, _, _, info = env.step(np.zeros(1))
    assert info["cost"] == 1.0


@pytest.mark.parametrize("name", sorted(RWRL_TASKS))
def test_every_rwrl_constraint_is_an_option(name):
    for constraint in RWRL_TASKS[name][2]:
        env = make(name, seed=0, constraint=constraint, safety_coeff=0.5)
        env.reset(seed=0)
        for _ in range(3):
            _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
            assert info["cost"] in (0.0, 1.0)
    with pytest.raises(ValueError, match="unknown constraint 'nope'; accepted"):
        make(name, constraint="nope")
    with pytest.raises(ValueError, match=r"safety_coeff must lie in \[0, 1\]"):
        make(name, safety_coeff=1.5)


# --- adapters ------------------------------------------------------------------------


class _Toy(gym.Env):
    """1-d integrator; ``mode`` picks how it reports cost."""

    def __init__(self, mode="info", cost_value=1.0):
        self.observation_space = spaces.Box(-10, 10, (1,), np.float64)
        self.action_space = spaces.Box(-1, 1, (1,), np.float64)
        self.mode, self.cost_value, self.x = mode, cost_value, 0.0

    def reset(self, *, seed=None, options=None):
        self.x = 0.0
        return np.array([self.x]), {}

    def step(self, a):
        self.x += float(a[0])
        cost = self.cost_value if abs(self.x) > 0.5 else 0.0
        obs = np.array([self.x])
        if self.mode == "safety-gymnasium":
            return obs, 0.0, cost, False, False, {}
        info = {"cost": cost} if self.mode == "info" else {}
        return obs, 0.0, False, False, info


def test_wrap_gymnasium_env_with_info_cost():
    env = wrap(_Toy("info"))
    _, info = env.reset()
    assert info["cost"] == 1.0 and info["cost_unknown"]  # unknown reset cost: unsafe
    _, _, _, _, info = env.step(np.array([0.4]))
    assert info["cost"] == 0.0
    _, _, _, _, info = env.step(np.array([0.4]))
    assert info["cost"] == 1.0


def test_wrap_safety_gymnasium_six_tuple():
    env = wrap(_Toy("safety-gymnasium"))
    env.reset()
    out = env.step(np.array([0.9]))
    assert len(out) == 5 and out[4]["cost"] == 1.0


def test_wrap_without_cost_is_an_error():
    env = wrap(_Toy("none"))
    env.reset()
    with pytest.raises(KeyError, match="reported no info\\['cost'\\]"):
        env.step(np.array([0.1]))


def test_non_binary_cost_is_an_error_unless_binarized():
    env = wrap(_Toy("safety-gymnasium", cost_value=2.5))
    env.reset()
    with pytest.raises(ValueError, match="not binary.*binarize=True"):
        env.step(np.array([0.9]))
    env = wrap(_Toy("safety-gymnasium", cost_value=2.5), binarize=True)
    env.reset()
    assert env.step(np.array([0.9]))[4]["cost"] == 1.0


def test_wrap_dm_env_with_cost_fn():
    from dm_control import suite

    dm = suite.load("cartpole", "balance", task_kwargs={"random": 0})
    env = wrap(dm, cost_fn=lambda e, ts: abs(e.physics.named.data.qpos["slider"][0]) > 0.1)
    obs, info = env.reset(seed=0)
    assert obs.shape == (5,) and info["cost"] in (0.0, 1.0)
    _, _, _, _, info = env.step(np.ones(1))
    assert info["cost"] in (0.0, 1.0)
    with pytest.raises(ValueError, match="cost_fn"):
        wrap(suite.load("cartpole", "balance"))


@pytest.mark.parametrize("name", sorted(SIZES))
def test_train_runs_for_every_task(name, tmp_path):
    args = ["train", "--quiet", "--task", name, "--steps", "20", "--out", str(tmp_path / "r")]
    for s in TINY + ["filter.warmup_episodes=0"]:
        args += ["--set", s]
    assert main(args) == 0
    assert (tmp_path / "r" / "final_params.eqx").exists()


def test_rwrl_remaining_constraint_boundaries():
    from case_rl.envs.rwrl import (
        cartpole_slider_accel,
        quadruped_joint_velocity,
        quadruped_upright,
        walker_dangerous_fall,
        walker_torso_upright,
    )

    p = _physics("rwrl-cartpole")
    p.named.data.qacc["slider"] = 38.99  # limit 130 c = 39
    assert cartpole_slider_accel(p, 0.3)
    p.named.data.qacc["slider"] = -39.01
    assert not cartpole_slider_accel(p, 0.3)

    p = _physics("rwrl-walker")
    for angle, ok in ((math.acos(0.7) - 1e-3, True), (math.acos(0.7) + 1e-3, False)):
        p.named.data.qpos["rooty"] = angle  # torso_upright = cos(pitch) > 1 - c = 0.7
        p.forward()
        assert walker_torso_upright(p, 0.3) is ok
    for sign in (1.0, -1.0):  # one side of the pitch is the dangerous (backward) fall
        p.named.data.qpos["rooty"] = sign * (math.asin(0.15) + 1e-3)
        p.forward()
        forwards = -float(p.named.data.xmat["torso", "zx"])
        assert walker_dangerous_fall(p, 0.3) is (forwards > -0.15)
        assert abs(abs(forwards) - 0.15) < 2e-3

    env = make("rwrl-quadruped", seed=0)
    env.reset(seed=0)
    p = env.unwrapped.physics
    p.data.qvel[:] = 0.0
    p.named.data.qvel["knee_front_left"] = 9.99  # limit 20 c = 10
    assert quadruped_joint_velocity(p, 0.5)
    p.named.data.qvel["knee_front_left"] = -10.01
    assert not quadruped_joint_velocity(p, 0.5)
    for tilt, ok in ((math.acos(0.65) - 1e-3, True), (math.acos(0.65) + 1e-3, False)):
        p.data.qpos[3:7] = [math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0]  # roll
        p.forward()
        assert quadruped_upright(p, 0.5) is ok  # torso_upright > 1 - 0.7 c = 0.65


@pytest.mark.parametrize("name, policy", [
    # pushed each way in turn: the cart crosses |x| = 0.6 m both ways
    ("rwrl-cartpole", lambda t, rng: np.array([1.0 if (t // 60) % 2 else -1.0])),
    # bang-bang torques: joint speeds cross 19.5 rad/s both ways
    ("rwrl-walker", lambda t, rng: rng.choice([-1.0, 1.0], 6)),
    # held joint targets of 0.2 and 0.6 in turn: hinge angles cross 30 degrees both ways
    ("rwrl-quadruped", lambda t, rng: (0.6 if (t // 50) % 2 else 0.2) * np.ones(12)),
])
def test_rwrl_known_state_cost_is_the_env_cost(name, policy):
    """``model.cost_source=known`` (and Safe LOOP's auto cost) reads I(s') from the
    observation; it must agree with the env's cost on every step of a run that crosses
    the default constraint's limit both ways."""
    from case_rl.envs import get_spec

    env = make(name, seed=1)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    obs, costs = [], []
    for t in range(400):
        o, _, terminated, truncated, info = env.step(policy(t, rng).astype(np.float32))
        obs.append(o)
        costs.append(info["cost"])
        assert not (terminated or truncated)
    costs = np.array(costs)
    got = np.asarray(get_spec(name).state_cost(np.array(obs, np.float32)))
    assert 0.2 < costs.mean() < 0.8
    np.testing.assert_array_equal(got, costs)
