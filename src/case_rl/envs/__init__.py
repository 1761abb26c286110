"""Constrained tasks behind one API (see ``registry.make``)."""

from case_rl.envs.quad2d import EPISODE_STEPS, Quad2DEnv
from case_rl.envs.registry import CostChecked, TaskSpec, get_spec, make, register, task_names

register(TaskSpec(
    name="quad2d-stab", suite="safe-control-gym",
    factory=lambda init_state="inside": Quad2DEnv("stab", init_state),
    episode_steps=EPISODE_STEPS, constraint="state box (x, xd, z, zd, theta, thetad)",
    cost_limit=0.1))
register(TaskSpec(
    name="quad2d-track", suite="safe-control-gym",
    factory=lambda init_state="inside": Quad2DEnv("track", init_state),
    episode_steps=EPISODE_STEPS, constraint="state box (x, xd, z, zd, theta, thetad)",
    cost_limit=0.1))

__all__ = ["CostChecked", "Quad2DEnv", "TaskSpec", "get_spec", "make", "register", "task_names"]
