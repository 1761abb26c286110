"""TD3-Lagrangian / TD3-PID (OmniSafe 0.5): ``config.py`` and ``losses.py``; the update loop
and the thin agent class are shared with SAC in ``agents/offpolicy.py``."""
