"""The project's error classes: every error case-rl raises on purpose derives from
:class:`CaseRLError`, so the command line prints it as one line (``case-rl: error: ...``)
and a programming error keeps its traceback. Each also derives from the built-in class a
caller would expect (``ValueError`` for a bad value, ``KeyError`` for an unknown name, ...),
so ``except ValueError`` keeps working."""


class CaseRLError(Exception):
    """Base class of the errors case-rl raises on purpose."""

    def __str__(self) -> str:  # KeyError's str() would quote the message
        return str(self.args[0]) if len(self.args) == 1 else super().__str__()


class TrainingDivergedError(CaseRLError, RuntimeError):
    """An update produced a non-finite loss, parameter or Lagrange multiplier (or a
    multiplier above ``actor.max_lagrange``); nothing of that update was kept."""


class InputError(CaseRLError, ValueError):
    """A value handed to case-rl is not accepted (an observation, an action, a shape)."""


class EnvError(CaseRLError, ValueError):
    """An environment broke the task API (non-finite or float32-overflowing outputs, no or
    a non-binary cost, a space case-rl cannot learn on)."""


class MissingCostError(EnvError, KeyError):
    """An environment step or reset without ``info["cost"]``."""


class EnvTypeError(CaseRLError, TypeError):
    """An object that is not an environment case-rl can wrap."""


class TaskError(CaseRLError, KeyError):
    """An unknown task name or a task factory that cannot be imported."""


class RunFilesError(CaseRLError, FileNotFoundError):
    """A run directory, its files or an artifact are missing."""


class DataError(CaseRLError, RuntimeError):
    """The replay buffer cannot give what an update asks for."""


class MissingDependencyError(CaseRLError, ImportError):
    """An optional dependency a command needs is not installed."""
