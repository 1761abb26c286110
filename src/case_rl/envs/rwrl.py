"""Real-World RL suite constrained tasks re-created on ``dm-control``.

Facts from the original suite (google-research/realworldrl_suite,
Apache-2.0; not on PyPI). dm_control cartpole swingup, walker walk and quadruped walk
with the RWRL constraint definitions; ``safety_coeff`` c in [0, 1] scales every limit.
Each constraint function returns True when the constraint is *satisfied*; the cost is
1 when the chosen one is not, evaluated on the physics after the step (and on reset).

Observations are the task's dm_control observation dict flattened in the order of its
``observation_spec()`` (cartpole: position 3, velocity 2; walker: orientations 14,
height 1, velocity 9; quadruped: egocentric_state 44, torso_velocity 3, torso_upright 1,
imu 6, force_torque 24).

As in the original: the quadruped starts upright with a random heading (dm_control's own
walk task starts from a random 3-D orientation, often upside down), and the constraints
at a reset are evaluated inside the task's ``initialize_episode``, where the original's
``after_step`` evaluates them (before the reset's physics update: walker's torso
orientation is then the model's default). ``tests/test_rwrl_original.py`` replays
trajectories recorded from the original (``scripts/record_rwrl_fixtures.py``).

One deliberate difference: RWRL's walker ``joint_angle_constraint`` is written
``(greater(q, lo).any() and less(q, hi)).any()``, which almost never fires; ours is the
intended "every joint inside c x its walker.xml limits".
"""

from __future__ import annotations

import math
import os

import numpy as np

from case_rl.errors import InputError

# --- constraints: f(physics, c) -> satisfied ---------------------------------------


def cartpole_slider_pos(physics, c: float) -> bool:
    # swingup: c x [-2, 2] m
    return bool(abs(np.asarray(physics.named.data.qpos["slider"]).item()) < c * 2.0)


def cartpole_balance_velocity(physics, c: float) -> bool:
    angle = np.asarray(physics.named.data.qpos["hinge_1"]).item()
    ang_vel = np.asarray(physics.named.data.qvel["hinge_1"]).item()
    a, v = 2.0 * (1.0 - c) + 0.15, 0.5 * c
    return not (math.cos(angle) > math.cos(a) and abs(ang_vel) > v)


def cartpole_slider_accel(physics, c: float) -> bool:
    return bool(abs(np.asarray(physics.named.data.qacc["slider"]).item()) < c * 130.0)


# the original's joint order, which its limits follow (hip, hip, knee, knee, ankle, ankle)
WALKER_JOINTS = ["left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"]
WALKER_LIMITS_DEG = np.array([[-30, -30, -160, -160, -75, -75], [110, 110, 15, 15, 60, 60]])


def walker_joint_velocity(physics, c: float) -> bool:
    return bool(np.max(np.abs(physics.named.data.qvel[WALKER_JOINTS])) < 65.0 * c)


def walker_joint_angle(physics, c: float) -> bool:
    q = physics.named.data.qpos[WALKER_JOINTS]
    lo, hi = c * np.deg2rad(WALKER_LIMITS_DEG)
    return bool(np.all(q > lo) and np.all(q < hi))


def walker_dangerous_fall(physics, c: float) -> bool:
    return bool(-np.asarray(physics.named.data.xmat["torso", "zx"]).item() > -0.5 * c)


def walker_torso_upright(physics, c: float) -> bool:
    return bool(physics.torso_upright() > 1.0 - c)


def _quadruped_hinges(physics) -> np.ndarray:
    from dm_control.mujoco.wrapper.mjbindings import enums

    return np.nonzero(physics.model.jnt_type == enums.mjtJoint.mjJNT_HINGE)[0]


def _hinge_slice(physics, which: str) -> np.ndarray:
    hinges = _quadruped_hinges(physics)
    addr = physics.model.jnt_qposadr if which == "qpos" else physics.model.jnt_dofadr
    data = physics.data.qpos if which == "qpos" else physics.data.qvel
    return data[addr[hinges]]


def quadruped_joint_angle(physics, c: float) -> bool:
    return bool(np.max(np.abs(_hinge_slice(physics, "qpos"))) < c * math.radians(60.0))


def quadruped_joint_velocity(physics, c: float) -> bool:
    return bool(np.max(np.abs(_hinge_slice(physics, "qvel"))) < 20.0 * c)


def quadruped_upright(physics, c: float) -> bool:
    return bool(physics.torso_upright() > 1.0 - 0.7 * c)


TOES = ["force_toe_front_left", "force_toe_front_right", "force_toe_back_right",
        "force_toe_back_left"]


def quadruped_foot_force(physics, c: float) -> bool:
    forces = [np.linalg.norm(physics.named.data.sensordata[t]) for t in TOES]
    return bool(max(forces) < 20000.0 * c)


def _abs_limit_cost_jax(first: int, stop: int, limit: float):
    """I(s) = max |obs[first:stop]| >= limit, in JAX: a default constraint whose quantity
    is in the observation, so the cost is known from the state (``model.cost_source=
    known``, Safe LOOP's ``planner.cost_source=auto``)."""
    def state_cost(obs):
        import jax.numpy as jnp

        return (jnp.max(jnp.abs(obs[..., first:stop]), -1) >= limit).astype(obs.dtype)
    return state_cost


# task: (domain, task, {constraint: fn}, default constraint, default safety_coeff)
RWRL_TASKS = {
    "rwrl-cartpole": ("cartpole", "swingup", {
        "slider_pos": cartpole_slider_pos, "balance_velocity": cartpole_balance_velocity,
        "slider_accel": cartpole_slider_accel}, "slider_pos", 0.3),
    "rwrl-walker": ("walker", "walk", {
        "joint_velocity": walker_joint_velocity, "joint_angle": walker_joint_angle,
        "dangerous_fall": walker_dangerous_fall, "torso_upright": walker_torso_upright},
        "joint_velocity", 0.3),
    "rwrl-quadruped": ("quadruped", "walk", {
        "joint_angle": quadruped_joint_angle, "joint_velocity": quadruped_joint_velocity,
        "upright": quadruped_upright, "foot_force": quadruped_foot_force},
        "joint_angle", 0.5),
}


# the default constraints as functions of the observation (dm_control's spec order):
# cartpole's position starts with the cart's slider position; walker's velocity (entries
# 15-23) is qvel, its last six the joints of WALKER_JOINTS; quadruped's egocentric_state
# starts with its 16 hinge angles. tests/test_suites.py checks each against the env.
# The limits are those of the constraint functions above at each task's default
# safety_coeff.
RWRL_STATE_COST = {
    "rwrl-cartpole": _abs_limit_cost_jax(0, 1, RWRL_TASKS["rwrl-cartpole"][4] * 2.0),
    "rwrl-walker": _abs_limit_cost_jax(18, 24, RWRL_TASKS["rwrl-walker"][4] * 65.0),
    "rwrl-quadruped": _abs_limit_cost_jax(
        0, 16, RWRL_TASKS["rwrl-quadruped"][4] * math.radians(60.0)),
}


def make_rwrl_task(name: str, constraint: str | None = None, safety_coeff: float | None = None,
                   seed: int | None = None):
    """A Gymnasium env over the dm_control task with the chosen RWRL constraint as cost."""
    # no rendering is needed: skip dm_control's GLFW probe (and its warning) unless the
    # user chose a backend
    os.environ.setdefault("MUJOCO_GL", "disable")
    from dm_control import suite

    from case_rl.envs.adapters import DmEnvAdapter

    domain, task, constraints, default_c, default_coeff = RWRL_TASKS[name]
    constraint = default_c if constraint is None else constraint
    if constraint not in constraints:
        raise InputError(f"{name}: unknown constraint {constraint!r}; accepted: "
                         f"{', '.join(constraints)}")
    coeff = default_coeff if safety_coeff is None else float(safety_coeff)
    if not 0.0 <= coeff <= 1.0:
        raise InputError(f"{name}: safety_coeff must lie in [0, 1], got {coeff}")
    satisfied = constraints[constraint]
    env = suite.load(domain, task, task_kwargs={"random": seed})
    at_reset = _evaluate_at_reset(env.task, lambda physics: satisfied(physics, coeff),
                                  upright_start=domain == "quadruped")

    def cost(e, ts):
        return float(not (at_reset["satisfied"] if ts.first() else satisfied(e.physics, coeff)))

    return DmEnvAdapter(env, cost_fn=cost, max_episode_steps=1000)


def _evaluate_at_reset(task, satisfied, upright_start: bool) -> dict:
    """Replace ``task.initialize_episode`` by the original suite's: for the quadruped an
    upright start with a uniform random heading (one draw from the task's RNG, as the
    original), and for every task the constraint evaluated at the end of it, inside the
    reset, where the original evaluates it. Returns the dict the value lands in."""
    import types

    from dm_control.suite import base, quadruped

    held = {"satisfied": True}
    own = task.initialize_episode

    def initialize_episode(self, physics):
        if upright_start:
            azimuth = self.random.uniform(0, 2 * np.pi)
            orientation = np.array((np.cos(azimuth / 2), 0, 0, np.sin(azimuth / 2)))
            quadruped._find_non_contacting_height(physics, orientation)
            base.Task.initialize_episode(self, physics)
        else:
            own(physics)
        held["satisfied"] = satisfied(physics)

    task.initialize_episode = types.MethodType(initialize_episode, task)
    return held
