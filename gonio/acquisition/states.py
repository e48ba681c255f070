"""The vocabulary of a run: its states, the changes allowed between them, and the kinds of event.

Modelled on bluesky's ``RunEngine`` states: one :class:`RunState` enum and
one transition table, from which every derived set (final states, states
that accept readings, actions a state allows) is computed, so the store,
the engine and the API cannot disagree.  Both enums are :class:`~enum.StrEnum`,
so a member *is* its stored string: ``RunState.RUNNING == "running"``, it
goes into SQLite and JSON unchanged, and a value read back compares equal::

    from gonio.acquisition.states import RunState, EventKind, can_change

    can_change(RunState.PAUSED, RunState.RUNNING)   # True
    RunState("failed") in RESUMABLE_STATES          # True
    store.add_event(run_id, EventKind.FAULT, {...})

States::

    created --start--> running --(every entry stored)--> completed
                       running --pause--> paused --resume (or start)--> running
    created, running, paused, interrupted, failed --abort--> aborted
    running --device error--> failed (the reason says which), resumable
    running --(the process died; found at the next start)--> interrupted, resumable
"""

from __future__ import annotations

import enum

__all__ = [
    "ALLOWED_ACTIONS",
    "EventKind",
    "FINAL_STATES",
    "READING_STATES",
    "RESUMABLE_STATES",
    "RunState",
    "STOPPED_STATES",
    "TRANSITIONS",
    "can_change",
]


class RunState(enum.StrEnum):
    """Where a run is; the value is what the store keeps in ``runs.state``."""

    #: Not started.
    CREATED = "created"
    #: The engine is measuring.
    RUNNING = "running"
    #: Stopped on request; resumable.
    PAUSED = "paused"
    #: Every entry measured.
    COMPLETED = "completed"
    #: Stopped for good on request.
    ABORTED = "aborted"
    #: Stopped by an error (the run's ``reason`` says which); resumable once the cause is fixed.
    FAILED = "failed"
    #: The process that ran it died; found so at the next start, resumable.
    INTERRUPTED = "interrupted"


class EventKind(enum.StrEnum):
    """The kinds of event a run records (``events.kind``) and listeners hear."""

    #: A state change: ``{"state", "previous", "reason"}``.
    STATE = "state"
    #: A stored reading (told to listeners only, never stored as an event: the reading is).
    READING = "reading"
    #: The device answered: ``{"device", "identity", ...}``.
    CONNECTED = "connected"
    #: A dark check and lamp reference was taken and stored.
    CALIBRATION = "calibration"
    #: The serial link needed retries, dropped damaged replies or reconnected during an entry.
    LINK = "link"
    #: A device error that stopped the run (or was survived): ``{"error", "message", ...}``.
    FAULT = "fault"
    #: What a session's exposures were: ``{"pre", "remeasured_dark", "remeasured_saturated", "exposures",
    #: "exposure_seconds", "rig_seconds", "policy"}`` (at the end of each session).
    EXPOSURE = "exposure"
    #: A held-out error estimate of the online reconstruction.
    ESTIMATE = "estimate"
    #: A new version of the online reconstruction's table.
    RECONSTRUCTION = "reconstruction"
    #: The lamp references of a run drifted out of the range the drift correction trusts: ``{"message", ...}``.
    LAMP = "lamp"


#: ``state -> states it may change to`` (setting the present state again is allowed too).
TRANSITIONS: dict[RunState, tuple[RunState, ...]] = {
    RunState.CREATED: (RunState.RUNNING, RunState.ABORTED, RunState.FAILED),
    RunState.RUNNING: (RunState.PAUSED, RunState.COMPLETED, RunState.ABORTED, RunState.FAILED,
                       RunState.INTERRUPTED),
    RunState.PAUSED: (RunState.RUNNING, RunState.ABORTED, RunState.FAILED, RunState.INTERRUPTED),
    RunState.INTERRUPTED: (RunState.RUNNING, RunState.ABORTED, RunState.FAILED),
    RunState.COMPLETED: (),
    RunState.ABORTED: (),
    RunState.FAILED: (RunState.RUNNING, RunState.ABORTED),
}

#: States a run never leaves.
FINAL_STATES = tuple(state for state, becomes in TRANSITIONS.items() if not becomes)

#: States that set a run's ``finished`` time (a failed run that is resumed has it cleared).
STOPPED_STATES = (RunState.COMPLETED, RunState.ABORTED, RunState.FAILED)

#: States in which a run accepts readings (a reading in flight when a pause was asked for still lands).
READING_STATES = (RunState.RUNNING, RunState.PAUSED)

#: States from which ``start`` (or ``resume``) goes on at the first unmeasured entry.
RESUMABLE_STATES = tuple(state for state, becomes in TRANSITIONS.items()
                         if RunState.RUNNING in becomes and state != RunState.CREATED)


def can_change(state, new_state) -> bool:
    """Whether a run in ``state`` may change to ``new_state`` (staying where it is is always allowed)."""
    state, new_state = RunState(state), RunState(new_state)
    return new_state == state or new_state in TRANSITIONS[state]


def _allowed_actions(state):
    becomes = TRANSITIONS[state]
    actions = []
    if state == RunState.RUNNING:
        actions.append("pause")
    elif RunState.RUNNING in becomes:
        actions.append("start")
        if state != RunState.CREATED:
            actions.append("resume")
    if RunState.ABORTED in becomes:
        actions.append("abort")
    return tuple(actions)


#: The actions each state allows (``start``/``resume`` on a paused, failed or interrupted run goes
#: on at its first unmeasured entry; ``completed`` and ``aborted`` allow nothing).
ALLOWED_ACTIONS: dict[RunState, tuple[str, ...]] = {state: _allowed_actions(state) for state in RunState}
