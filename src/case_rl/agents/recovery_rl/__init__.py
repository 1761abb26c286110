"""Model-based Recovery RL: ``config.py``, ``agent.py`` (Q_risk, the trigger, CEM recovery);
the CEM optimiser is ``core/planners.py``."""
