"""case-rl: CASE (constrained model-based actor-critic with a safety filter) in JAX."""

__version__ = "0.1.0"
