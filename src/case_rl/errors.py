"""The project's error classes: every error case-rl raises on purpose derives from
:class:`CaseRLError`, so the command line can print it as one line and let a programming
error keep its traceback."""


class CaseRLError(Exception):
    """Base class of the errors case-rl raises on purpose."""


class TrainingDivergedError(CaseRLError, RuntimeError):
    """An update produced a non-finite loss, parameter or Lagrange multiplier (or a
    multiplier above ``actor.max_lagrange``); nothing of that update was kept."""
