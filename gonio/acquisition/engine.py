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

What a run does, in its own thread (one per run):

1. open the device (``device_factory(run["device"])``), ``connect``, ``identify``,
   ``home``, lamp on;
2. calibrate: a lamp-off dark check and a lamp reference
   (:meth:`Calibration.take <gonio.devices.calibration.Calibration.take>`),
   stored; a fresh reference every ``reference_every`` readings follows the
   lamp's drift, and one is taken after every pause;
3. for every plan entry **not** in ``store.measured_entries(run_id)``, in plan
   order: ``move_to`` (returns once settled), ``measure`` -- when the reading
   is saturated, again at a quarter of the exposure, at most
   ``saturation_retries`` times -- and ``store.add_reading`` with the raw
   counts and the calibrated reflectance
   (:func:`~gonio.devices.calibration.reflectance`, the reference rescaled to
   the reading's exposure); the reading is committed before any listener
   hears of it;
4. lamp off, close the device.

Exposure: the run's ``options["exposure_ms"]``, else the plan's
``exposure_ms``, else the engine's ``exposure_ms``; the lamp reference is
taken at the same exposure.

States (the store's, :data:`gonio.acquisition.store.TRANSITIONS`; the store
records every change as an event ``"state"``)::

    created --start--> running --(every entry stored)--> completed
                       running --pause--> paused --resume (or start)--> running
    created, running, paused, interrupted, failed --abort--> aborted
    running --DeviceError (after the driver's own retries)--> failed, with the reason
    running --(process killed; store.mark_interrupted() at the next start-up)--> interrupted
    interrupted, failed --start (or resume)--> running

The actions each state allows (:data:`ALLOWED`) are derived from the
store's changes, so the two never disagree: ``completed`` and ``aborted``
allow nothing.

``pause`` takes effect once the current entry is stored; ``abort`` at the
next step (the device is not thread-safe, so the run's thread sends the
``STOP``, after the move or exposure in progress).  A run restarted after a
pause, a fault or a crash goes on at its first unmeasured entry: the store
refuses a second reading of an entry, and an entry whose reading was not
committed when the process died is simply measured again, so no reading is
lost and none is duplicated.  One run per device at a time
(:class:`DeviceBusy`); a transition a state does not allow raises
:class:`InvalidTransition`, naming the state and what it allows.

Readings are committed by a writer thread of the run while its main
thread moves to the next entry, in transactions of what arrives within
:data:`COMMIT_WAIT_S`, so the store's fsync overlaps the next moves and
exposures instead of adding to them, once per batch; what was queued is
committed before the run reports itself paused, aborted, failed or
completed.

Listeners (:meth:`RunEngine.add_listener`) are called in the run's threads
with one dict per event: ``{"kind": "reading", "run_id", "entry", "cell",
"reading_id", "reflectance", "done", "planned"}`` after each stored reading,
``{"kind": "state", "run_id", "state", "previous", "reason"}`` after each
state change.  They must be quick (hand the work to another thread, as
:class:`gonio.acquisition.online.OnlineReconstruction` does); an exception
in a listener is logged and otherwise ignored.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time

from ..devices.base import DeviceError, Pose
from ..devices.calibration import Calibration, CalibrationError, reflectance
from ..devices.kinematics import cos_theta_i
from ..devices.rig_model import RigModel
from ..errors import GonioError
from . import store as _store
from .estimate import DEFAULT_EXPOSURE_MS
from .states import ALLOWED_ACTIONS, FINAL_STATES, RunState

log = logging.getLogger(__name__)

#: A fresh lamp reference after this many readings (follows lamp drift).
DEFAULT_REFERENCE_EVERY = 500
#: How many times a saturated reading is taken again, each at a quarter of the exposure.
DEFAULT_SATURATION_RETRIES = 8
#: Readings per second are measured over this many recent readings.
RATE_WINDOW = 200
#: Readings measured but not yet committed, at most (the writer thread's queue).
WRITE_QUEUE = 2048
#: Driver counters (``SerialRig.stats``) whose growth during an entry is recorded as a ``"link"`` event.
LINK_COUNTERS = ("retries", "damaged", "reconnects")
#: Seconds an action waits for a run's thread to take up again or to end.
END_WAIT_S = 30.0
#: Most readings the writer commits in one transaction.
WRITE_BATCH = 256
#: Seconds the writer gathers readings after the first of a batch before it commits them: a
#: transaction per reading cost a disk flush each (14,535 commits for 15,000 readings of a fast
#: simulator), CPU the rig's own exchanges need.  Nothing is reported before its commit, so a
#: reading is at most this much later in the progress, and a crash inside the window loses only
#: readings nobody heard of, which the resumed run measures again.
COMMIT_WAIT_S = 0.05

CREATED, RUNNING, PAUSED, COMPLETED, ABORTED, FAILED, INTERRUPTED = RunState
STATES = tuple(RunState)
#: The actions each state allows.
ALLOWED = ALLOWED_ACTIONS


class EngineError(GonioError, RuntimeError):
    """A run cannot do what was asked."""


class InvalidTransition(EngineError):
    """The action is not allowed in the run's present state; ``state`` and ``allowed`` say what is."""

    def __init__(self, run_id, state, action, allowed=None, detail=None):
        self.run_id = run_id
        self.state = state
        self.action = action
        self.allowed = tuple(ALLOWED.get(state, ()) if allowed is None else allowed)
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
    def __init__(self, run_id):
        super().__init__(f"no run {run_id!r} in the store")

    def __str__(self):
        return self.args[0]


def _first_line(text):
    return str(text).splitlines()[0] if str(text) else ""


def _entry_index(entry):
    return int(entry["entry"])


def plan_entries(plan):
    """The entries of a plan as the store gives it back (a dict with ``entries``, or a Plan)."""
    entries = plan["entries"] if isinstance(plan, dict) else plan.entries
    return list(entries)


# Devices in use by a run of any engine of this process: {device key: run id}.
_DEVICES_LOCK = threading.Lock()
_DEVICES_IN_USE: dict[str, object] = {}


def _device_key(device):
    return str(device).strip()


class _Run:
    """What the engine keeps about a run while its thread lives."""

    def __init__(self, run_id, device, planned, done):
        self.run_id = run_id
        self.device_name = device
        self.planned = planned
        self.done = done
        self.state = RUNNING
        self.pause_requested = False
        self.abort_requested = False
        self.abort_reason = None
        self.condition = threading.Condition()
        self.thread = None
        self.started = time.time()
        self.times = collections.deque(maxlen=RATE_WINDOW)
        self.session_readings = 0
        self.saturation_retries = 0
        self.saturated_readings = 0
        self.calibrations = 0
        self.finished = threading.Event()


def _reading_args(index, cell, pose_deg, reading):
    """The positional arguments of ``store.add_reading`` after the run id (reflectance apart)."""
    return (index, cell, pose_deg, [float(c) for c in reading.counts], float(reading.dark),
            float(reading.full_well), float(reading.exposure_ms), int(reading.gain), int(reading.flags),
            float(reading.time))


class _Writer:
    """Commits a run's readings in a thread of its own while the run's thread goes on to the next entry.

    The store commits readings to disk (an fsync) before it returns; done
    here, that wait overlaps the next moves and exposures instead of adding
    to them, and the readings that arrive within COMMIT_WAIT_S of the first
    of a batch are committed together, in one transaction.  Listeners hear of a reading from this
    thread, once it is committed.  A reading still queued when the process
    dies was never committed and is measured again on resume; one the store
    already holds (skipped by ``Store.add_readings``) counts as done.
    (A child process committing instead was measured too: its pipe and
    acknowledgements cost more than the shared GIL.)
    """

    def __init__(self, engine, live):
        self.engine = engine
        self.live = live
        self.queue = queue.Queue(maxsize=WRITE_QUEUE)
        self.error = None
        self.thread = threading.Thread(target=self._loop, name=f"gonio-run-{live.run_id}-writer", daemon=True)
        self.thread.start()

    def put(self, args, rho):
        if self.error is not None:
            raise self.error
        self.queue.put((args, rho))

    def drain(self):
        """Wait until every queued reading is committed; re-raises the writer's error."""
        self.queue.join()
        if self.error is not None:
            raise self.error

    def close(self):
        self.queue.put(None)
        self.thread.join()

    def _loop(self):
        while True:
            batch = [self.queue.get()]
            # What arrives within COMMIT_WAIT_S goes into the same transaction:
            # one disk flush for the lot, so the writer keeps up with the rig.
            deadline = time.monotonic() + COMMIT_WAIT_S
            while len(batch) < WRITE_BATCH and batch[-1] is not None:
                left = deadline - time.monotonic()
                try:
                    batch.append(self.queue.get(timeout=left) if left > 0 else self.queue.get_nowait())
                except queue.Empty:
                    break
            readings = [item for item in batch if item is not None]
            try:
                if readings and self.error is None:  # after an error the run fails; nothing more is stored
                    self._commit(readings)
            except BaseException as error:
                self.error = error
            finally:
                for _ in batch:
                    self.queue.task_done()
            if batch[-1] is None:
                return

    def _commit(self, readings):
        engine, live = self.engine, self.live
        # None: stored already (by a writer of a process that died): nothing lost
        ids = engine.store.add_readings(live.run_id, [(*args, rho) for args, rho in readings])
        for (args, rho), reading_id in zip(readings, ids):
            engine._committed(live, args[0], args[1], reading_id, rho)


class RunEngine:
    """Runs plans on devices, one background thread per run, recording everything in a store.

    Parameters
    ----------
    store : gonio.acquisition.store.Store
    device_factory : callable, optional
        ``device_factory(device)`` -> an unconnected :class:`~gonio.devices.base.Device`
        for a run's ``device`` field (default: ``SerialRig(device, rig=rig)``).
    rig : RigModel, optional
        The rig's geometry (default the reference rig).
    exposure_ms : float, optional
        Exposure of a run whose options and plan name none (default
        :data:`DEFAULT_EXPOSURE_MS`).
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
        self._runs: dict[object, _Run] = {}
        self._lock = threading.RLock()
        self._listeners = []

    # ------------------------------------------------------------------ listeners

    def add_listener(self, listener):
        """Call ``listener(event_dict)`` for every stored reading and state change (in the run's thread)."""
        with self._lock:
            self._listeners.append(listener)
        return listener

    def remove_listener(self, listener):
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def _notify(self, event):
        for listener in list(self._listeners):
            try:
                listener(event)
            except Exception:  # a listener must never stop a run
                log.exception("run engine listener %r failed on %s", listener, event.get("kind"))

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

    def active_runs(self):
        return [run_id for run_id, live in list(self._runs.items()) if not live.finished.is_set()]

    @staticmethod
    def allowed_actions(state):
        return ALLOWED.get(state, ())

    def progress(self, run_id):
        """``{"run_id", "state", "done", "planned", "fraction", "readings_per_s", "eta_s", ...}``.

        ``readings_per_s`` is over the last :data:`RATE_WINDOW` readings of
        this session (None before two); ``eta_s`` the remaining readings at
        that rate (0 once done, None while unknown).
        """
        live = self._runs.get(run_id)
        if live is not None and live.finished.is_set():
            # The thread has ended: the store has the last word on the state
            # (a failed run may since have been aborted), the counters stay.
            return dict(self._live_progress(live), state=self._get_run(run_id)["state"])
        if live is None:
            run = self._get_run(run_id)
            planned, done = run["planned"], run["readings"]
            return {"run_id": run_id, "state": run["state"], "done": done, "planned": planned,
                    "fraction": done / planned if planned else 1.0, "readings_per_s": None,
                    "eta_s": 0.0 if done >= planned else None, "session_readings": 0,
                    "saturation_retries": 0, "saturated_readings": 0, "calibrations": 0}
        return self._live_progress(live)

    @staticmethod
    def _live_progress(live):
        times = list(live.times)
        rate = None
        if len(times) >= 2 and times[-1] > times[0]:
            rate = (len(times) - 1) / (times[-1] - times[0])
        remaining = max(live.planned - live.done, 0)
        eta = 0.0 if remaining == 0 else (remaining / rate if rate else None)
        return {"run_id": live.run_id, "state": live.state, "done": live.done, "planned": live.planned,
                "fraction": live.done / live.planned if live.planned else 1.0, "readings_per_s": rate,
                "eta_s": eta, "session_readings": live.session_readings,
                "saturation_retries": live.saturation_retries, "saturated_readings": live.saturated_readings,
                "calibrations": live.calibrations, "elapsed_s": time.time() - live.started}

    # ------------------------------------------------------------------ actions

    def _event(self, run_id, kind, data=None):
        try:
            self.store.add_event(run_id, kind, data)
        except Exception:
            log.exception("could not store event %s of run %s", kind, run_id)

    def _set_state(self, run_id, state, previous, reason=None, live=None):
        """Record a state change (the store adds its ``"state"`` event) and tell the listeners."""
        self.store.set_state(run_id, state, reason=reason)
        if live is not None:
            live.state = state
        self._notify({"kind": "state", "run_id": run_id, "state": state, "previous": previous,
                      "reason": reason})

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
            if live.state != PAUSED:
                raise InvalidTransition(run_id, live.state, "start")
        self._wake(live)  # outside the lock: the run's thread takes up again by itself

    def _start_thread(self, run_id):
        """Start a thread for a run no thread of this engine holds (called with ``_lock`` held)."""
        run = self._get_run(run_id)
        state = run["state"]
        if "start" not in ALLOWED.get(state, ()):
            detail = None
            if state == RUNNING:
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
            live = _Run(run_id, device, len(entries), done)
            live.state = state
            self._runs[run_id] = live
            options = dict(run.get("options") or {})
            options.setdefault("exposure_ms", plan.get("exposure_ms") or self.exposure_ms)
            self._set_state(run_id, RUNNING, state, live=live)
            live.thread = threading.Thread(target=self._work, args=(live, entries, options),
                                           name=f"gonio-run-{run_id}", daemon=True)
            live.thread.start()
        except BaseException:
            with _DEVICES_LOCK:
                if _DEVICES_IN_USE.get(key) == run_id:
                    del _DEVICES_IN_USE[key]
            if live is not None:
                live.finished.set()
            raise

    def _busy_in_store(self, run_id, key):
        """A run on the same device the store says is running (another engine or process)."""
        try:
            runs = self.store.list_runs()
        except Exception:
            return None
        for other in runs:
            if other["id"] != run_id and other["state"] == RUNNING and _device_key(other["device"]) == key:
                return other["id"]
        return None

    @staticmethod
    def _wake(live, timeout=END_WAIT_S):
        """Take back a pause request and wait until the run is no longer paused (its state stored)."""
        with live.condition:
            live.pause_requested = False
            live.condition.notify_all()
            live.condition.wait_for(lambda: live.state != PAUSED or live.finished.is_set(), timeout)

    def _ending(self, run_id, timeout):
        """The run's live record, once its thread is done with an end state it has already stored.

        Between storing ``failed`` (or completed, aborted) and letting go of
        the device a thread still counts as active; an action sent in that
        moment waits for it, then goes by the store, instead of being refused.
        """
        live = self._runs.get(run_id)
        if live is not None and live.state in (COMPLETED, ABORTED, FAILED) and not live.finished.is_set():
            live.finished.wait(timeout)
        return live

    def pause(self, run_id, wait=True, timeout=30.0):
        """Pause once the current entry is stored; with ``wait`` return when the run is paused.

        Raises :class:`InvalidTransition` unless the run is running in this engine.
        """
        live = self._runs.get(run_id)
        if live is None or live.finished.is_set():
            state = self._get_run(run_id)["state"]
            detail = "no thread of this engine runs it" if state == RUNNING else None
            raise InvalidTransition(run_id, state, "pause", detail=detail)
        with live.condition:
            if live.state != RUNNING or live.abort_requested:
                raise InvalidTransition(run_id, live.state, "pause")
            if live.pause_requested:
                return
            live.pause_requested = True
            live.condition.notify_all()
            if wait:
                live.condition.wait_for(lambda: live.state != RUNNING or live.finished.is_set(), timeout)

    def resume(self, run_id, timeout=END_WAIT_S):
        """Resume a paused run (or start a failed or interrupted one again).

        A paused run is running again (its state stored) when this returns,
        so a caller that reads the state next sees ``running``.
        """
        live = self._ending(run_id, timeout)
        if live is not None and not live.finished.is_set():
            with live.condition:
                if not (live.state == PAUSED or live.pause_requested):
                    raise InvalidTransition(run_id, live.state, "resume")
            self._wake(live, timeout)
            return
        state = self._get_run(run_id)["state"]
        if "resume" not in ALLOWED.get(state, ()):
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
                live.condition.notify_all()
            if wait:
                live.finished.wait(timeout)
            return
        state = self._get_run(run_id)["state"]
        if "abort" not in ALLOWED.get(state, ()):
            raise InvalidTransition(run_id, state, "abort")
        self._set_state(run_id, ABORTED, state, reason=reason or "aborted by the user")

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
                live.abort_reason = "__shutdown__"
                live.condition.notify_all()
        for live in lives:
            live.finished.wait(timeout)

    # ------------------------------------------------------------------ the run's thread

    def _committed(self, live, entry, cell, reading_id, rho):
        """A reading is committed (called by the writer): count it and tell the listeners."""
        live.done += 1
        live.session_readings += 1
        live.times.append(time.monotonic())
        self._notify({"kind": "reading", "run_id": live.run_id, "entry": entry, "cell": cell,
                      "reading_id": reading_id, "reflectance": rho, "done": live.done, "planned": live.planned})

    def _check_control(self, live, writer, session):
        """Between steps: honour an abort (returns True) or a pause (waits here)."""
        if live.abort_requested:
            return True
        if not live.pause_requested:
            return False
        writer.drain()  # the readings taken so far are committed before the run reports itself paused
        with live.condition:
            if live.abort_requested:
                return True
            if not live.pause_requested:
                return False
            self._set_state(live.run_id, PAUSED, RUNNING, live=live)
            live.condition.notify_all()
            live.condition.wait_for(lambda: live.abort_requested or not live.pause_requested)
            if live.abort_requested:
                return True
            self._set_state(live.run_id, RUNNING, PAUSED, live=live)
            live.condition.notify_all()  # resume() waits to see the run running again
        session["recalibrate"] = True  # the lamp may have drifted while paused
        return False

    def _calibrate(self, live, device, exposure_ms, dark, why):
        calibration = Calibration.take(device, exposure_ms, dark=dark)
        ref = calibration.reference
        record = {"exposure_ms": ref.exposure_ms, "gain": ref.gain, "counts": list(ref.counts),
                  "dark": ref.dark, "full_well": ref.full_well, "time": ref.time,
                  "after_readings": live.done, "why": why}
        if calibration.dark is not None:
            record["dark_counts"] = list(calibration.dark.counts)
            record["dark_residual"] = [float(x) for x in calibration.dark_residual]
        self._store_calibration(live.run_id, calibration, record)
        live.calibrations += 1
        return calibration

    def _store_calibration(self, run_id, calibration, record):
        ref = calibration.reference
        self.store.add_calibration(run_id, ref.exposure_ms, ref.gain, list(ref.counts), ref.dark, time=ref.time)
        self._event(run_id, "calibration", record)

    def _link_trouble(self, device, before, run_id, entry):
        """Record an event ``"link"`` when the entry's exchanges needed retries; returns the new counters.

        A driver that keeps ``stats`` (SerialRig does) retries a garbled or
        lost reply by itself; the run goes on, but a lab wants to see a
        flaky cable before it fails, so each entry that needed it is noted
        with what happened.
        """
        stats = getattr(device, "stats", None)
        if stats is None:
            return None
        now = {key: int(stats.get(key, 0)) for key in LINK_COUNTERS}
        if before is not None and now != before:
            self._event(run_id, "link", {"entry": entry,
                                         **{key: now[key] - before[key] for key in LINK_COUNTERS}})
        return now

    def _measure(self, live, device, exposure_ms, retries):
        reading = device.measure(exposure_ms)
        tries = 0
        while reading.saturated and tries < retries:
            tries += 1
            live.saturation_retries += 1
            reading = device.measure(reading.exposure_ms / 4.0)
        return reading

    def _work(self, live, entries, options):
        run_id = live.run_id
        exposure_ms = float(options.get("exposure_ms", self.exposure_ms))
        reference_every = int(options.get("reference_every", self.reference_every))
        retries = int(options.get("saturation_retries", self.saturation_retries))
        device = None
        end_state, reason = COMPLETED, None
        writer = _Writer(self, live)
        try:
            device = self.device_factory(live.device_name)
            device.connect()
            info = device.identify()
            self._event(run_id, "connected", {"device": live.device_name, "identity": info,
                                              "exposure_ms": exposure_ms, "resume_at": live.done})
            device.home()
            device.set_lamp(True)
            calibration = self._calibrate(live, device, exposure_ms, self.dark_check, "start")
            since_reference = 0
            session = {"recalibrate": False}
            measured = self.store.measured_entries(run_id)
            aborted = False
            link = self._link_trouble(device, None, run_id, None)
            for entry in entries:
                index = _entry_index(entry)
                if index in measured:
                    continue
                if self._check_control(live, writer, session):
                    aborted = True
                    break
                if session["recalibrate"] or (reference_every and since_reference >= reference_every):
                    why = "resume" if session["recalibrate"] else "drift"
                    calibration = self._calibrate(live, device, exposure_ms, False, why)
                    session["recalibrate"] = False
                    since_reference = 0
                pose = Pose.from_degrees(entry["pose_deg"])
                device.move_to(pose)
                if live.abort_requested:
                    aborted = True
                    break
                reading = self._measure(live, device, exposure_ms, retries)
                link = self._link_trouble(device, link, run_id, index)
                rho = None
                if not reading.saturated:
                    rho = reflectance(reading, calibration, cos_theta_i(pose), rescale=True)
                    rho = [float(x) for x in rho]
                else:
                    live.saturated_readings += 1
                writer.put(_reading_args(index, int(entry["cell"]), list(entry["pose_deg"]), reading), rho)
                since_reference += 1
            writer.drain()
            if aborted:
                if live.abort_reason == "__shutdown__":
                    end_state, reason = INTERRUPTED, "the service shut down"
                else:
                    end_state, reason = ABORTED, live.abort_reason or "aborted by the user"
                try:
                    device.stop()
                except DeviceError as error:
                    self._event(run_id, "fault", {"error": type(error).__name__, "message": str(error),
                                                  "while": "stopping after abort"})
            else:
                missing = len(entries) - len(self.store.measured_entries(run_id))
                if missing > 0:  # cannot happen unless the store lost rows: say so rather than complete
                    end_state, reason = FAILED, f"{missing} plan entries have no stored reading"
        except (DeviceError, CalibrationError) as error:
            end_state, reason = FAILED, f"{type(error).__name__}: {_first_line(error)}"
            self._event(run_id, "fault", {"error": type(error).__name__, "message": str(error),
                                          "transcript": list(getattr(error, "transcript", ())),
                                          "entry_done": live.done})
            if device is not None:
                try:
                    device.stop()
                except Exception:
                    pass
        except Exception as error:  # a bug or a store failure: never leave the run "running"
            log.exception("run %s failed", run_id)
            end_state, reason = FAILED, f"internal error: {type(error).__name__}: {_first_line(error)}"
            self._event(run_id, "fault", {"error": type(error).__name__, "message": str(error),
                                          "internal": True})
        finally:
            try:
                writer.drain()  # what was measured before an abort or a fault is kept
            except Exception as error:
                if end_state != FAILED:
                    end_state, reason = FAILED, f"internal error: {type(error).__name__}: {_first_line(error)}"
            writer.close()
            if device is not None:
                try:
                    device.set_lamp(False)
                except Exception:
                    pass
                try:
                    device.close()
                except Exception:
                    pass
            try:
                self._set_state(run_id, end_state, live.state, reason=reason, live=live)
            except Exception:
                log.exception("could not record the end of run %s", run_id)
            with _DEVICES_LOCK:
                if _DEVICES_IN_USE.get(_device_key(live.device_name)) == run_id:
                    del _DEVICES_IN_USE[_device_key(live.device_name)]
            with live.condition:
                live.finished.set()
                live.condition.notify_all()


__all__ = ["ALLOWED", "DEFAULT_EXPOSURE_MS", "DEFAULT_REFERENCE_EVERY", "DeviceBusy", "EngineError",
           "FINAL_STATES", "InvalidTransition", "RunEngine", "RunNotFound", "STATES"]
