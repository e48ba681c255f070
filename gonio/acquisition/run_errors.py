"""What the run engine raises when a run cannot do what was asked.

Every error derives from :class:`EngineError` (a
:class:`~gonio.errors.GonioError` and a :class:`RuntimeError`); the API maps
:class:`RunNotFound` to 404 and :class:`InvalidTransition` and
:class:`DeviceBusy` to 409 Conflict::

    from gonio.acquisition.run_errors import InvalidTransition

    try:
        engine.pause(run_id)
    except InvalidTransition as error:
        print(error.state, error.allowed)     # "completed", ()
"""

from __future__ import annotations

from ..errors import GonioError
from .states import ALLOWED_ACTIONS

__all__ = ["DeviceBusy", "EngineError", "InvalidTransition", "RunNotFound"]


class EngineError(GonioError, RuntimeError):
    """A run cannot do what was asked."""


class InvalidTransition(EngineError):
    """The action is not allowed in the run's present state; ``state`` and ``allowed`` say what is."""

    def __init__(self, run_id, state, action, allowed=None, detail=None):
        self.run_id = run_id
        self.state = state
        self.action = action
        self.allowed = tuple(ALLOWED_ACTIONS.get(state, ()) if allowed is None else allowed)
        what = ", ".join(self.allowed) if self.allowed else "nothing (the run is over)"
        message = f"run {run_id} is {state}: cannot {action} it; a {state} run allows {what}"
        if detail:
            message += f" ({detail})"
        super().__init__(message)


class DeviceBusy(EngineError):
    """Another run is using the device (the API answers 409 Conflict)."""

    def __init__(self, device, run_id, busy_run):
        self.device = device
        self.run_id = run_id
        self.busy_run = busy_run
        super().__init__(f"device {device} is busy with run {busy_run}: pause-and-abort or wait for it "
                         f"to end before starting run {run_id}")


class RunNotFound(EngineError, KeyError):
    """The store has no run of that id (the API answers 404)."""

    def __init__(self, run_id):
        super().__init__(f"no run {run_id!r} in the store")

    def __str__(self):
        return self.args[0]
