"""Constrained tasks behind one API (see ``registry.make``) and ``wrap`` for users' envs."""

from functools import partial

from case_rl.envs.adapters import wrap
from case_rl.envs.quad2d import EPISODE_STEPS, Quad2DEnv
from case_rl.envs.registry import CostChecked, TaskSpec, get_spec, make, register, task_names
from case_rl.envs.rwrl import RWRL_STATE_COST, RWRL_TASKS, make_rwrl_task
from case_rl.envs.velocity import VELOCITY_TASKS, make_velocity_task

# cost_limit l of eq. (1) is in units of the gamma_safe = 0.9 discounted cost return
# (at most 10): 0.1 is a steady violation rate of about 1 % (docs/tasks.md).
COST_LIMIT = 0.1

for _name in ("stab", "track"):
    register(TaskSpec(
        name=f"quad2d-{_name}", suite="safe-control-gym",
        factory=partial(lambda task, init_state="inside": Quad2DEnv(task, init_state), _name),
        episode_steps=EPISODE_STEPS, constraint="state box (x, xd, z, zd, theta, thetad)",
        cost_limit=COST_LIMIT, state_cost=Quad2DEnv.state_cost_jax))

# Table 3: eps_safe 0.5 except Walker 2.5
_VELOCITY_EPS = {"SafetyWalker2dVelocity-v1": 2.5}
for _name, (_base, _v1, _v0, _measure) in VELOCITY_TASKS.items():
    register(TaskSpec(
        name=_name, suite="safety-gymnasium",
        factory=partial(make_velocity_task, _name), episode_steps=1000,
        constraint=f"{'xy speed' if _measure == 'xy' else 'x-velocity'} > {_v1} (v1)",
        cost_limit=COST_LIMIT, eps_safe=_VELOCITY_EPS.get(_name, 0.5),
        terminates=_name != "SafetyHalfCheetahVelocity-v1"))  # the cheetah cannot fall

for _name, (_domain, _task, _cons, _default, _coeff) in RWRL_TASKS.items():
    register(TaskSpec(
        name=_name, suite="rwrl (dm_control)", factory=partial(make_rwrl_task, _name),
        episode_steps=1000, constraint=f"{_default}, safety_coeff {_coeff}",
        cost_limit=COST_LIMIT, state_cost=RWRL_STATE_COST[_name],
        terminates=False))  # dm_control's walk and swing-up end at their time limit only

__all__ = ["CostChecked", "Quad2DEnv", "TaskSpec", "get_spec", "make", "register",
           "task_names", "wrap"]
