"""SAC-Lagrangian / SAC-PID (OmniSafe 0.5): ``config.py`` and ``losses.py``; the update loop
and the thin agent class are shared with TD3 in ``agents/offpolicy.py``."""
