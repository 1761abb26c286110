"""CASE: constrained model-based actor-critic with a pessimistic safety filter (the paper).

``config.py`` (Table 3), ``imagination.py`` (rollouts through the ensemble),
``critics.py`` (TD(lambda) value and safety critics), ``actor.py`` (eq. (3) and lambda),
``agent.py`` (the jitted steps and the thin class that holds their state).
"""

from case_rl.agents.case.agent import CASEAgent
from case_rl.agents.case.config import CASEConfig

__all__ = ["CASEAgent", "CASEConfig"]
