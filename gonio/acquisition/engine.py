"""The run engine: a plan says what to measure, the engine measures it (as Bluesky's RunEngine does).

::

    from gonio.acquisition.engine import RunEngine
    from gonio.acquisition.store import Store

    store = Store("runs.sqlite")
    store.mark_interrupted()                      # at service start: runs a dead process left "running"
    engine = RunEngine(store)                     # devices: SerialRig(run's device URL)
    run_id = store.create_run(plan_id, "socket://127.0.0.1:7777")
    engine.start(run_id)                          # returns at once; the run goes on in a thread
    engine.pause(run_id); engine.resume(run_id); engine.abort(run_id)
    engine.progress(run_id)                       # {"done", "planned", "readings_per_s", "eta_s", ...}
    engine.wait(run_id)                           # the state it ended in

This module is the control API and the run threads: one thread per run
(what it does on the device: :mod:`gonio.acquisition.run_loop`), one
writer thread of the run committing its readings in batches
(:mod:`gonio.acquisition.writer`), the live state of a run while its
thread lives (:mod:`gonio.acquisition.live_run`), and the errors an action
raises (:mod:`gonio.acquisition.run_errors`).

Exposure (:func:`gonio.acquisition.exposure.exposure_options`): the run's
``options["exposure"]`` (``"auto"`` or ms) or ``options["exposure_ms"]``,
else the plan's ``exposure`` (``"auto"``, with its budget) or
``exposure_ms``, else the engine's ``exposure_ms``; the lamp reference is
taken at the fixed exposure (for auto, the plan's ``exposure_ms``).  The options the engine reads are checked
(:mod:`gonio.acquisition.run_options`): one it cannot use fails the run
with the reason.  A run's threads end with it and close their store
connections as they go.

States (:data:`gonio.acquisition.states.TRANSITIONS`; the store records
every change as an event ``"state"``)::

    created --start--> running --(every entry stored)--> completed
                       running --pause--> paused --resume (or start)--> running
    created, running, paused, interrupted, failed --abort--> aborted
    running --DeviceError (after the driver's own retries)--> failed, with the reason
    running --(process killed; store.mark_interrupted() at the next start-up)--> interrupted
    running, paused --shutdown--> interrupted
    interrupted, failed --start (or resume)--> running

The actions each state allows are
:data:`~gonio.acquisition.states.ALLOWED_ACTIONS`, derived from the same
table, so the two never disagree: ``completed`` and ``aborted`` allow
nothing.

``pause`` takes effect once the current entry is stored; ``abort`` at the
next step (the device is not thread-safe, so the run's thread sends the
``STOP``, after the move or exposure in progress).  A run restarted after a
pause, a fault or a crash goes on at its first unmeasured entry: the store
refuses a second reading of an entry, and an entry whose reading was not
committed when the process died is simply measured again, so no reading is
lost and none is duplicated.  One run per device at a time
(:class:`~gonio.acquisition.run_errors.DeviceBusy`); a transition a state
does not allow raises :class:`~gonio.acquisition.run_errors.InvalidTransition`,
naming the state and what it allows.

A reading is committed before any listener hears of it, and what was
queued is committed before the run reports itself paused, aborted, failed
or completed.  Listeners (:meth:`RunEngine.add_listener`) are called in the
run's threads with one dict per event: ``{"kind": "reading", "run_id",
"entry", "cell", "reading_id", "reflectance", "done", "planned"}`` after
each stored reading, ``{"kind": "state", "run_id", "state", "previous",
"reason"}`` after each state change.  They must be quick (hand the work to
another thread, as :class:`gonio.acquisition.online.OnlineReconstruction`
does); an exception in a listener is logged and otherwise ignored.
"""

from __future__ import annotations

import logging
import sys
import threading

from ..devices.rig_model import RigModel
from ..devices.sensor import SensorModel
from . import store as _store
from .estimate import DEFAULT_EXPOSURE_MS
from .exposure import exposure_options
from .live_run import LiveRun, live_progress
from .recorder import RunRecorder
from .run_errors import DeviceBusy, InvalidTransition, RunNotFound
from .run_loop import DEFAULT_REFERENCE_EVERY, DEFAULT_SATURATION_RETRIES, RunLoop, RunSettings
from .run_options import RunOptionError, check_run_options
from .states import ALLOWED_ACTIONS, STOPPED_STATES, EventKind, RunState

__all__ = ["END_WAIT_S", "RUN_SWITCH_INTERVAL_S", "RunEngine", "favour_run_threads", "plan_entries"]

log = logging.getLogger(__name__)

#: Seconds an action waits for a run's thread to take up again or to end.
END_WAIT_S = 30.0
#: The interpreter's thread switch interval in a process that runs acquisitions (Python's default: 5 ms).
RUN_SWITCH_INTERVAL_S = 0.0005


def favour_run_threads():
    """Shorten this process's thread switch interval to :data:`RUN_SWITCH_INTERVAL_S` (``sys.setswitchinterval``).

    A run thread gives up the GIL at every serial read and write and gets it
    back only when the thread holding it (the reading writer, an HTTP
    request, a reconstruction's Python steps) is asked to let go: after the
    switch interval.  At Python's 5 ms that wait, several times per reading,
    throttles the acquisition whenever another thread is busy.  Called by
    the processes whose job is to run acquisitions (``gonio acquire``,
    ``gonio demo``, ``gonio serve``); a library user running a
    :class:`RunEngine` in a busy process may call it too.
    """
    sys.setswitchinterval(RUN_SWITCH_INTERVAL_S)


def plan_entries(plan):
    """The entries of a plan as the store gives it back (a dict with ``entries``, or a Plan)."""
    entries = plan["entries"] if isinstance(plan, dict) else plan.entries
    return list(entries)


# Devices in use by a run of any engine of this process: {device key: run id}.
_DEVICES_LOCK = threading.Lock()
_DEVICES_IN_USE: dict[str, object] = {}


def _device_key(device):
    return str(device).strip()


def _release_device(live):
    """The run's device is free again (unless another run took it meanwhile)."""
    key = _device_key(live.device_name)
    with _DEVICES_LOCK:
        if _DEVICES_IN_USE.get(key) == live.run_id:
            del _DEVICES_IN_USE[key]


class RunEngine:
    """Runs plans on devices, one background thread per run, recording everything in a store.

    Parameters
    ----------
    store : gonio.acquisition.store.Store
    device_factory : callable, optional
        ``device_factory(device)`` -> an unconnected :class:`~gonio.devices.base.Device`
        for a run's ``device`` field (default: ``SerialRig(device, rig=rig)``).
    rig : RigModel, optional
        The rig's geometry (default the reference rig); its ``sensor`` gives
        each reading's sigma unless the run's plan embeds a rig with a
        ``sensor`` table (docs/sensor.md).
    exposure_ms : float, optional
        Exposure of a run whose options and plan name none (default
        :data:`~gonio.acquisition.plan.DEFAULT_EXPOSURE_MS`).
    reference_every, saturation_retries
        Defaults of a run; a run's ``options`` (``reference_every``,
        ``saturation_retries``) override them.
    dark_check : bool
        Take a lamp-off exposure at the first calibration of a session and
        check it against the rig's dark level.
    """

    def __init__(self, store, device_factory=None, rig=None, *, exposure_ms=None,
                 reference_every=DEFAULT_REFERENCE_EVERY, saturation_retries=DEFAULT_SATURATION_RETRIES,
                 dark_check=True):
        self.store = store
        self.rig = rig if rig is not None else RigModel.default()
        if device_factory is None:
            from ..devices.serial_rig import SerialRig

            rig_model = self.rig

            def device_factory(device):
                return SerialRig(device, rig=rig_model)
        self.device_factory = device_factory
        self.exposure_ms = DEFAULT_EXPOSURE_MS if exposure_ms is None else float(exposure_ms)
        self.reference_every = int(reference_every)
        self.saturation_retries = int(saturation_retries)
        self.dark_check = bool(dark_check)
        self._runs: dict[object, LiveRun] = {}
        self._lock = threading.RLock()
        self._recorder = RunRecorder(store)

    # ------------------------------------------------------------------ listeners

    def add_listener(self, listener):
        """Call ``listener(event_dict)`` for every stored reading and state change (in the run's thread)."""
        return self._recorder.add_listener(listener)

    def remove_listener(self, listener):
        self._recorder.remove_listener(listener)

    # ------------------------------------------------------------------ queries

    def _get_run(self, run_id):
        try:
            return self.store.get_run(run_id)
        except _store.NotFound:
            raise RunNotFound(run_id) from None

    def state(self, run_id):
        """The run's state: the live one while its thread runs, else the store's."""
        live = self._runs.get(run_id)
        if live is not None and not live.finished.is_set():
            return live.state
        return self._get_run(run_id)["state"]

    def is_active(self, run_id):
        """Whether a thread of this engine is running (or holding paused) the run."""
        live = self._runs.get(run_id)
        return live is not None and not live.finished.is_set()

    def has_run(self, run_id):
        """Whether a thread of this engine runs the run or has run it (since this engine was made)."""
        return run_id in self._runs

    def active_runs(self):
        return [run_id for run_id, live in list(self._runs.items()) if not live.finished.is_set()]

    @staticmethod
    def allowed_actions(state):
        return ALLOWED_ACTIONS.get(state, ())

    def progress(self, run_id):
        """``{"run_id", "state", "done", "planned", "fraction", "readings_per_s", "eta_s", ...}``.

        ``readings_per_s`` is over the last
        :data:`~gonio.acquisition.live_run.RATE_WINDOW` readings of this
        session (None before two); ``eta_s`` the remaining readings at that
        rate (0 once done, None while unknown).
        """
        live = self._runs.get(run_id)
        if live is not None and live.finished.is_set():
            # The thread has ended: the store has the last word on the state
            # (a failed run may since have been aborted), the counters stay.
            return dict(live_progress(live), state=self._get_run(run_id)["state"])
        if live is None:
            run = self._get_run(run_id)
            planned, done = run["planned"], run["readings"]
            return {"run_id": run_id, "state": run["state"], "done": done, "planned": planned,
                    "fraction": done / planned if planned else 1.0, "readings_per_s": None,
                    "eta_s": 0.0 if done >= planned else None, "session_readings": 0,
                    "saturation_retries": 0, "saturated_readings": 0, "dim_readings": 0, "calibrations": 0,
                    "exposures": None}
        return live_progress(live)

    # ------------------------------------------------------------------ actions

    def start(self, run_id):
        """Start the run (or resume a paused or interrupted one) in a background thread.

        Returns once the run's thread is started (a paused run: once it is
        running again).  Raises :class:`InvalidTransition` from a state
        without ``start``, :class:`DeviceBusy` when another run holds the
        device.
        """
        self._ending(run_id, END_WAIT_S)
        with self._lock:
            live = self._runs.get(run_id)
            if live is None or live.finished.is_set():
                self._start_thread(run_id)
                return
            if live.state != RunState.PAUSED:
                raise InvalidTransition(run_id, live.state, "start")
        self._wake(live)  # outside the lock: the run's thread takes up again by itself

    def _start_thread(self, run_id):
        """Start a thread for a run no thread of this engine holds (called with ``_lock`` held)."""
        run = self._get_run(run_id)
        state = run["state"]
        if "start" not in ALLOWED_ACTIONS.get(state, ()):
            detail = None
            if state == RunState.RUNNING:
                detail = ("no thread of this engine runs it: another process does, or one died and "
                          "store.mark_interrupted() was not called at start-up")
            raise InvalidTransition(run_id, state, "start", detail=detail)
        device = run["device"]
        key = _device_key(device)
        with _DEVICES_LOCK:
            busy = _DEVICES_IN_USE.get(key)
            if busy is None:
                busy = self._busy_in_store(run_id, key)
            if busy is not None and busy != run_id:
                raise DeviceBusy(device, run_id, busy)
            _DEVICES_IN_USE[key] = run_id
        live = None
        try:
            plan = self.store.get_plan(run["plan_id"])
            entries = plan_entries(plan)
            done = len(self.store.measured_entries(run_id))
            live = LiveRun(run_id, device, len(entries), done)
            live.state = state
            self._runs[run_id] = live
            options = dict(run.get("options") or {})
            head = {key: value for key, value in plan.items() if key != "entries"}
            self._recorder.set_state(run_id, RunState.RUNNING, state, live=live)
            live.thread = threading.Thread(target=self._run_thread, args=(live, entries, options, head),
                                           name=f"gonio-run-{run_id}", daemon=True)
            live.thread.start()
        except BaseException:
            with _DEVICES_LOCK:
                if _DEVICES_IN_USE.get(key) == run_id:
                    del _DEVICES_IN_USE[key]
            if live is not None:
                live.finished.set()
            raise

    def _sensor(self, plan):
        """The sensor noise figures of a run: its plan's rig's ``sensor`` table, else the engine rig's."""
        table = (plan.get("rig") or {}).get("sensor")
        return self.rig.sensor if table is None else SensorModel.from_dict(table)

    def _settings(self, options, plan=None):
        """The run's options over its plan's exposure and sensor (``plan``: the plan file's fields) over the
        engine's defaults.

        :class:`~gonio.acquisition.run_options.RunOptionError` names an option the engine cannot use
        (:class:`~gonio.acquisition.exposure.ExposureError` an exposure setting).
        """
        check_run_options(options)
        plan = plan or {}
        spec = exposure_options(options, plan, self.exposure_ms)
        moves = (plan.get("travel_saved") or {}).get("planned_seconds")

        def option(name, default):
            value = options.get(name)
            return default if value is None else value

        return RunSettings(exposure_ms=spec.exposure_ms, exposure=spec,
                           move_seconds=float(moves) if isinstance(moves, (int, float)) else None,
                           reference_every=int(option("reference_every", self.reference_every)),
                           saturation_retries=int(option("saturation_retries", self.saturation_retries)),
                           dark_check=self.dark_check, sensor=self._sensor(plan))

    def _busy_in_store(self, run_id, key):
        """A run on the same device the store says is running (another engine or process)."""
        try:
            runs = self.store.list_runs()
        except Exception:
            return None
        for other in runs:
            if (other["id"] != run_id and other["state"] == RunState.RUNNING
                    and _device_key(other["device"]) == key):
                return other["id"]
        return None

    @staticmethod
    def _wake(live, timeout=END_WAIT_S):
        """Take back a pause request and wait until the run is no longer paused (its state stored)."""
        with live.condition:
            live.pause_requested = False
            live.condition.notify_all()
            live.condition.wait_for(lambda: live.state != RunState.PAUSED or live.finished.is_set(), timeout)

    def _ending(self, run_id, timeout):
        """The run's live record, once its thread is done with an end state it has already stored.

        Between storing ``failed`` (or completed, aborted) and letting go of
        the device a thread still counts as active; an action sent in that
        moment waits for it, then goes by the store, instead of being refused.
        """
        live = self._runs.get(run_id)
        if live is not None and live.state in STOPPED_STATES and not live.finished.is_set():
            live.finished.wait(timeout)
        return live

    def pause(self, run_id, wait=True, timeout=30.0):
        """Pause once the current entry is stored; with ``wait`` return when the run is paused.

        Raises :class:`InvalidTransition` unless the run is running in this engine.
        """
        live = self._runs.get(run_id)
        if live is None or live.finished.is_set():
            state = self._get_run(run_id)["state"]
            detail = "no thread of this engine runs it" if state == RunState.RUNNING else None
            raise InvalidTransition(run_id, state, "pause", detail=detail)
        with live.condition:
            if live.state != RunState.RUNNING or live.abort_requested:
                raise InvalidTransition(run_id, live.state, "pause")
            if live.pause_requested:
                return
            live.pause_requested = True
            live.condition.notify_all()
            if wait:
                live.condition.wait_for(lambda: live.state != RunState.RUNNING or live.finished.is_set(),
                                        timeout)

    def resume(self, run_id, timeout=END_WAIT_S):
        """Resume a paused run (or start a failed or interrupted one again).

        A paused run is running again (its state stored) when this returns,
        so a caller that reads the state next sees ``running``.
        """
        live = self._ending(run_id, timeout)
        if live is not None and not live.finished.is_set():
            with live.condition:
                if not (live.state == RunState.PAUSED or live.pause_requested):
                    raise InvalidTransition(run_id, live.state, "resume")
            self._wake(live, timeout)
            return
        state = self._get_run(run_id)["state"]
        if "resume" not in ALLOWED_ACTIONS.get(state, ()):
            raise InvalidTransition(run_id, state, "resume")
        self.start(run_id)

    def abort(self, run_id, reason=None, wait=True, timeout=30.0):
        """Abort the run (final): its thread stops the device after the step in progress.

        A run no thread runs (created, paused in a past process, failed,
        interrupted) is marked aborted at once.  With ``wait``, returns once
        the run's thread has ended.
        """
        live = self._ending(run_id, timeout)
        if live is not None and not live.finished.is_set():
            with live.condition:
                live.abort_requested = True
                live.abort_reason = reason
                live.shutting_down = False  # the last request wins: an abort after a shutdown aborts
                live.condition.notify_all()
            if wait:
                live.finished.wait(timeout)
            return
        state = self._get_run(run_id)["state"]
        if "abort" not in ALLOWED_ACTIONS.get(state, ()):
            raise InvalidTransition(run_id, state, "abort")
        self._recorder.set_state(run_id, RunState.ABORTED, state, reason=reason or "aborted by the user")

    def wait(self, run_id, timeout=None):
        """Wait for the run's thread to end (completed, aborted, failed); returns the run's state.

        A paused run's thread keeps waiting for ``resume``: ``wait`` returns
        after ``timeout`` with the state then.
        """
        live = self._runs.get(run_id)
        if live is not None:
            live.finished.wait(timeout)
        return self.state(run_id)

    def shutdown(self, timeout=10.0):
        """Stop every run of this engine for a service shutdown: each is left ``interrupted``.

        Each run stops after its current entry (the device stopped, lamp
        off) and can be started again later at its first unmeasured entry.
        """
        lives = [live for live in list(self._runs.values()) if not live.finished.is_set()]
        for live in lives:
            with live.condition:
                live.abort_requested = True
                live.shutting_down = True
                live.condition.notify_all()
        for live in lives:
            live.finished.wait(timeout)

    # ------------------------------------------------------------------ the run's thread

    def _run_thread(self, live, entries, options, plan=None):
        """The run's thread: the run loop stores the end state, then the device is let go.

        What goes wrong before the loop (an option it cannot use, no thread
        for the writer) fails the run with the reason: a run is never left
        ``running`` with its device held by a thread that has ended.
        """
        try:
            settings = self._settings(options, plan)
            RunLoop(self.store, self._recorder, self.device_factory, live, entries, settings).run()
        except Exception as error:
            self._fail_before_loop(live, error)
        finally:
            _release_device(live)
            try:
                self.store.release_thread()  # this thread's SQLite connection ends with it
            except Exception:
                log.exception("could not close the store connection of run %s's thread", live.run_id)
            with live.condition:
                live.finished.set()
                live.condition.notify_all()

    def _fail_before_loop(self, live, error):
        """Store ``failed``, with the reason, for a run whose loop did not run."""
        if isinstance(error, RunOptionError):
            reason = f"bad run options: {error}"
        else:
            log.error("run %s failed before it measured", live.run_id, exc_info=error)
            reason = f"internal error: {type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        self._recorder.event(live.run_id, EventKind.FAULT, {"error": type(error).__name__, "message": str(error),
                                                          "internal": not isinstance(error, RunOptionError)})
        try:
            self._recorder.set_state(live.run_id, RunState.FAILED, live.state, reason=reason, live=live)
        except Exception:
            log.exception("could not record the end of run %s", live.run_id)
