"""How the run engine tells what happened: events and state changes to the store, then to its listeners.

A listener is called with one dict per event, in the thread that recorded
it: ``{"kind": "reading", "run_id", "entry", "cell", "reading_id",
"reflectance", "done", "planned"}`` after each committed reading,
``{"kind": "state", "run_id", "state", "previous", "reason"}`` after each
stored state change.  Listeners must be quick; an exception in one is
logged and otherwise ignored (a listener never stops a run)::

    recorder = RunRecorder(store)
    recorder.add_listener(print)
    recorder.set_state(run_id, RunState.RUNNING, RunState.CREATED)   # stored, then told
    recorder.event(run_id, EventKind.CONNECTED, {"device": ...})      # stored only
"""

from __future__ import annotations

import logging
import threading

from .states import EventKind

__all__ = ["RunRecorder"]

log = logging.getLogger(__name__)


class RunRecorder:
    """The store's record of a run's events and states, and the listeners told of them afterwards."""

    def __init__(self, store):
        self.store = store
        self._lock = threading.Lock()
        self._listeners = []

    def add_listener(self, listener):
        """Call ``listener(event_dict)`` for every committed reading and state change; returns it."""
        with self._lock:
            self._listeners.append(listener)
        return listener

    def remove_listener(self, listener):
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def notify(self, event):
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:  # a listener must never stop a run
                log.exception("run engine listener %r failed on %s", listener, event.get("kind"))

    def event(self, run_id, kind, data=None):
        """Store an event of the run (a failure to store it is logged, never raised)."""
        try:
            self.store.add_event(run_id, kind, data)
        except Exception:
            log.exception("could not store event %s of run %s", kind, run_id)

    def set_state(self, run_id, state, previous, reason=None, live=None):
        """Record a state change (the store adds its ``"state"`` event) and tell the listeners."""
        self.store.set_state(run_id, state, reason=reason)
        if live is not None:
            live.state = state
        self.notify({"kind": EventKind.STATE, "run_id": run_id, "state": state, "previous": previous,
                     "reason": reason})

    def reading(self, live, entry, cell, reading_id, rho):
        """A reading of ``live``'s run is committed: count it and tell the listeners."""
        live.count_reading()
        self.notify({"kind": EventKind.READING, "run_id": live.run_id, "entry": entry, "cell": cell,
                     "reading_id": reading_id, "reflectance": rho, "done": live.done,
                     "planned": live.planned})
