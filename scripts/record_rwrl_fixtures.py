"""Reference trajectories from the original realworldrl_suite (tests/test_rwrl_original.py).

The original suite (google-research/realworldrl_suite, Apache-2.0) is not on PyPI: put a
checkout of its ``realworldrl_suite`` package on the path (it needs ``six`` besides what
case-rl installs) and run, from the repository root,

    PYTHONPATH=/path/to/checkout:/path/to/six python scripts/record_rwrl_fixtures.py

It writes ``tests/fixtures/rwrl/{task}.npz`` for the three RWRL tasks, each at its default
safety_coeff: the first observation of ``STARTS`` resets from seed ``START_SEED``; and
``EPISODES`` episodes of ``STEPS`` steps from seed ``TRAJ_SEED`` under a fixed action
sequence (a slow square wave plus noise in the unit box, so that every constraint is
crossed both ways), with the original's observation, reward and every constraint's
value (True = satisfied) at the reset and after each step, and walker's joint angles in
the original's joint order. Actions are drawn in the agents' [-1, 1] box and mapped onto
the env's bounds by the same formula as ``case_rl.envs.adapters.DmEnvAdapter``, so both
suites receive bit-identical actions.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

# task: (original domain, original task name, default safety_coeff, original constraint
# names -> case-rl's)
TASKS = {
    "rwrl-cartpole": ("cartpole", "realworld_swingup", 0.3, {
        "slider_pos_constraint": "slider_pos", "balance_velocity_constraint":
        "balance_velocity", "slider_accel_constraint": "slider_accel"}),
    "rwrl-walker": ("walker", "realworld_walk", 0.3, {
        "joint_angle_constraint": "joint_angle", "joint_velocity_constraint":
        "joint_velocity", "dangerous_fall_constraint": "dangerous_fall",
        "torso_upright_constraint": "torso_upright"}),
    "rwrl-quadruped": ("quadruped", "realworld_walk", 0.5, {
        "joint_angle_constraint": "joint_angle", "joint_velocity_constraint":
        "joint_velocity", "upright_constraint": "upright", "foot_force_constraint":
        "foot_force"}),
}
STARTS, START_SEED = 30, 100
EPISODES, STEPS, TRAJ_SEED = 2, 250, 7
OUT = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "rwrl"


def unit_actions(act_dim: int, rng: np.random.Generator) -> np.ndarray:
    """[EPISODES, STEPS, act_dim] in [-1, 1]: a square wave of period 160 steps, amplitude
    0.8, per component sign, plus uniform noise of width 0.6, clipped."""
    t = np.arange(STEPS)
    wave = 0.8 * np.sign(np.sin(2 * np.pi * (t + 40) / 160.0))[None, :, None]
    signs = rng.choice([-1.0, 1.0], (EPISODES, 1, act_dim))
    noise = rng.uniform(-0.6, 0.6, (EPISODES, STEPS, act_dim))
    return np.clip(signs * wave + noise, -1.0, 1.0)


def to_env_units(a, low, high):
    return low + (np.asarray(a, np.float64) + 1.0) * 0.5 * (high - low)  # as DmEnvAdapter


def flat(observation) -> np.ndarray:
    return np.concatenate([np.asarray(v, np.float64).ravel()
                           for k, v in observation.items() if k != "constraints"])


def load(domain: str, task: str, coeff: float, seed: int):
    import realworldrl_suite.environments as rwrl

    return rwrl.load(domain_name=domain, task_name=task, random=seed,
                     safety_spec=dict(enable=True, observations=True, safety_coeff=coeff),
                     environment_kwargs=dict(log_safety_vars=False, flat_observation=False))


def record(name: str) -> dict:
    domain, task, coeff, names = TASKS[name]
    env = load(domain, task, coeff, START_SEED)
    starts = np.stack([flat(env.reset().observation) for _ in range(STARTS)])
    env = load(domain, task, coeff, TRAJ_SEED)
    order = list(env.task.constraints)
    keep = [order.index(k) for k in names]
    spec = env.action_spec()
    low = np.broadcast_to(np.asarray(spec.minimum, np.float64), spec.shape)
    high = np.broadcast_to(np.asarray(spec.maximum, np.float64), spec.shape)
    actions = unit_actions(spec.shape[0], np.random.default_rng(TRAJ_SEED))
    obs, rewards, constraints, joint_pos = [], [], [], []
    for e in range(EPISODES):
        ts = env.reset()
        o, c, q = [flat(ts.observation)], [ts.observation["constraints"][keep]], []
        q.append(env.task.safety_vars(env.physics).get("joint_pos", np.zeros(0)))
        r = []
        for a in actions[e]:
            ts = env.step(to_env_units(a, low, high))
            o.append(flat(ts.observation))
            c.append(ts.observation["constraints"][keep])
            q.append(env.task.safety_vars(env.physics).get("joint_pos", np.zeros(0)))
            r.append(ts.reward)
        obs.append(o), constraints.append(c), rewards.append(r), joint_pos.append(q)
    return {"starts": starts.astype(np.float32), "actions": actions,
            "obs": np.asarray(obs, np.float32), "rewards": np.asarray(rewards, np.float64),
            "constraints": np.asarray(constraints, bool),
            "constraint_names": np.asarray(list(names.values())),
            "joint_pos": np.asarray(joint_pos, np.float64),
            "safety_coeff": np.asarray(coeff), "start_seed": np.asarray(START_SEED),
            "traj_seed": np.asarray(TRAJ_SEED)}


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "disable")
    OUT.mkdir(parents=True, exist_ok=True)
    for name in TASKS:
        data = record(name)
        np.savez_compressed(OUT / f"{name}.npz", **data)
        viol = 1.0 - data["constraints"].mean(axis=(0, 1))
        print(f"{name}: violation share per constraint "
              f"{dict(zip(data['constraint_names'], np.round(viol, 3)))}")


if __name__ == "__main__":
    main()
