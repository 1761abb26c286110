"""What the trainer, evaluation, bench and export need of an agent; none names a class.

An algorithm is a folder ``agents/<algo>/`` with its config (a :class:`case_rl.config.Config`),
its pure update functions, and a thin class that satisfies :class:`Agent`. It joins the
command line by one entry in ``case_rl/algos.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from case_rl.validation import as_float32_observation


class ActInfo(NamedTuple):
    """What a decision reports besides the action."""

    triggered: bool  # the method's safety mechanism replaced the task policy's action
    worst_value: float  # the method's safety estimate at this state (nan where it has none)


NO_SAFETY = ActInfo(False, float("nan"))


@runtime_checkable
class Agent(Protocol):
    """The contract. ``params`` (an Equinox module), ``opt_states`` and ``key`` are the whole
    learnt state: checkpoints serialise exactly these, so a resumed run is bit-exact."""

    cfg: Any
    obs_dim: int
    act_dim: int
    params: Any
    opt_states: Any
    key: Any
    # Poisson(1) bootstrap weights the replay buffer draws per transition (1 if unused)
    buffer_members: int
    # optional: metrics.csv columns of this agent's own, after the shared ones (the trainer
    # reads ``metric_columns`` if the agent has it; ``update`` returns their values)
    # optional: ``checkpoint_state() -> dict`` (JSON) and ``restore_checkpoint_state(dict)``
    # for host-side state beyond the arrays (CASE: whether its filter is armed), and
    # ``observe_cost(cost)``: in exploration, the cost I(s_t) of each state before the
    # decision in it (CASE: disarms a filter whose interventions fail)

    def act(self, obs: np.ndarray, explore: bool = True, use_filter: bool = True
            ) -> tuple[np.ndarray, np.ndarray, ActInfo]:
        """(applied action, the task policy's proposed action, ActInfo); ``use_filter``
        false runs the task policy alone (evaluation without the safety mechanism)."""

    def update(self, buffer, fresh: dict | None = None) -> dict[str, float]:
        """Learn after an episode from the replay buffer; ``fresh`` is that episode.
        Returns metrics: the shared ``metrics.csv`` columns it measures, its own
        ``metric_columns``, and anything else numeric (TensorBoard / W&B only)."""

    def safety_active(self, episode: int) -> bool:
        """Whether the safety mechanism may act in exploration episode ``episode``."""

    def begin_episode(self) -> None:
        """Reset per-episode decision state (e.g. a planner's warm start)."""

    def lagrange_multiplier(self) -> float | None:
        """lambda now; None for a method without one."""

    def decision(self, use_filter: bool) -> Callable:
        """A pure JAX function ``obs -> (action, policy_action, triggered, worst_value)``
        with the parameters baked in: what ``case-rl export`` serialises."""


def check_observation(obs, obs_dim: int) -> np.ndarray:
    """A float32 observation of the agent's shape, finite, or a clear error."""
    return as_float32_observation(obs, obs_dim)
