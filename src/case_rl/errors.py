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


class SafetyFilterError(CaseRLError, RuntimeError):
    """The safety mechanism could not certify any action at this state (a non-finite
    safety value or plan): it fails closed, so no action is returned. Raised by the agents'
    ``act`` (training, evaluation) and by ``case_rl.deploy`` alike; ``policy_action`` is
    the task policy's proposal (not certified), for logging."""

    def __init__(self, message: str, policy_action=None, worst_value=float("nan")):
        super().__init__(message)
        self.policy_action, self.worst_value = policy_action, worst_value


def filter_failure_message(obs, worst_value) -> str:
    """The one message both the trainer and deploy give for an uncertified decision."""
    import numpy as np

    obs = np.asarray(obs, np.float64)
    big = float(np.max(np.abs(obs))) if obs.size else 0.0
    cause = (f"the observation is of extreme magnitude (max |x| = {big:.3g}), beyond what the "
             "networks can evaluate in float32" if big > 1e15 else
             "the safety critic, model or policy overflows at this state (diverged or "
             "altered parameters)")
    return (f"safety filter: the safety value along the look-ahead is {worst_value!r} or the "
            f"recovery plan is non-finite, so no action can be certified safe here and none "
            f"is returned (the filter fails closed); {cause}. On a robot, catch "
            "SafetyFilterError and apply your own known-safe action (stop, hold)")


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
