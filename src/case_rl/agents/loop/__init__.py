"""LOOP / Safe LOOP: ``config.py`` (planner budget), ``agent.py`` (ARC over the ensemble
with a SAC terminal value); the planner itself is ``core/planners.py``."""
