"""The exception hierarchy of safectrl.

Every error the toolkit raises on purpose is a :class:`SafeCtrlError`. Each subclass names a
layer, and each message names the input, the problem and the fix.
"""

from __future__ import annotations


class SafeCtrlError(Exception):
    """Base class of every error safectrl raises on purpose.

    ``problem``: what is wrong, in words that name neither the input nor the fix, for a caller
    that says those itself (a shared stage whose checkpoint does not load is set aside and
    recomputed: its file is then elsewhere, and "delete it" is not what to do); the message when
    not given."""

    def __init__(self, *args: object, problem: str | None = None) -> None:
        super().__init__(*args)
        self.problem = problem if problem is not None else (str(args[0]) if args else "")


class TaskError(SafeCtrlError, ValueError):
    """A task file or task name is invalid (unknown key, wrong type, value out of range)."""


class ModelError(SafeCtrlError):
    """A robot or scene model cannot be loaded or does not have what is asked of it."""


class ActionError(SafeCtrlError, ValueError):
    """An action given to an environment or a controller is not finite or has the wrong shape."""


class SolverError(SafeCtrlError):
    """An optimisation solver failed, is infeasible, or is not installed."""


class ConfigError(SafeCtrlError, ValueError):
    """A configuration value (method, option, budget) is invalid."""


class Interrupted(SafeCtrlError):
    """A grid was stopped by SIGINT or SIGTERM: the runs in flight are left incomplete, and a rerun
    of the same command resumes."""
