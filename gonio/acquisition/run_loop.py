"""What one run does on its device, in the run's thread: connect, calibrate, measure every entry, stop.

:class:`RunLoop` is the body of a run thread of the
:class:`~gonio.acquisition.engine.RunEngine`; it goes through these steps:

1. open the device (``device_factory(run["device"])``), ``connect``,
   ``identify`` (an event ``connected``), ``home``, lamp on;
2. calibrate: a lamp-off dark check and a lamp reference
   (:meth:`Calibration.take <gonio.devices.calibration.Calibration.take>`;
   with the automatic exposure read to its target share of full well),
   stored with an event ``calibration``; a fresh reference every
   ``reference_every`` readings follows the lamp's drift, and one is taken
   after every pause;
3. for every plan entry **not** in ``store.measured_entries(run_id)``, in
   plan order: honour a pause (wait) or an abort (stop) asked for between
   steps, ``move_to`` (returns once settled), ``measure`` at the exposure
   the run's :class:`~gonio.acquisition.exposure.ExposurePolicy` chooses
   (fixed, or auto: a pre-exposure where nothing predicts the entry, a
   longer re-measure when dark, within the plan's time budget) -- when the
   reading is saturated, again at a quarter of the exposure, at most
   ``saturation_retries`` times -- and hand the raw counts with the
   calibrated reflectance (:func:`~gonio.devices.calibration.reflectance`,
   the reference rescaled to the reading's exposure) and its standard
   deviation (:func:`~gonio.devices.sensor.reflectance_sigma`, from the
   settings' sensor) to the run's
   :class:`~gonio.acquisition.writer.ReadingWriter`; an entry whose
   exchanges needed retries is noted as an event ``link``;
4. commit what is queued, record an event ``exposure`` (the session's
   pre-exposures, re-measures, exposures and the rig time they took), then
   lamp off, close the device, and store the
   end state: ``completed``; ``aborted`` (``interrupted`` when the abort was
   the service shutting down); ``failed`` on a device or calibration error
   (an event ``fault`` with the driver's transcript) or on an internal
   error.

What was queued is committed before the run reports itself paused,
aborted, failed or completed::

    loop = RunLoop(store, recorder, device_factory, live, entries,
                   RunSettings(exposure_ms=100.0, reference_every=500, saturation_retries=8,
                               dark_check=True))
    loop.run()          # returns once the end state is stored
"""

from __future__ import annotations

import dataclasses
import functools
import logging

from ..devices.base import DeviceError, Pose
from ..devices.calibration import Calibration, CalibrationError
from ..devices.kinematics import cos_theta_i
from ..devices.sensor import SensorModel, calibrated
from .exposure import ExposurePolicy, ExposureSpec, expose_entry
from .states import EventKind, RunState
from .writer import ReadingWriter, reading_args

__all__ = ["DEFAULT_REFERENCE_EVERY", "DEFAULT_SATURATION_RETRIES", "LINK_COUNTERS", "RunLoop", "RunSettings"]

log = logging.getLogger(__name__)

#: A fresh lamp reference after this many readings (follows lamp drift).
DEFAULT_REFERENCE_EVERY = 500
#: How many times a saturated reading is taken again, each at a quarter of the exposure.
DEFAULT_SATURATION_RETRIES = 8
#: Driver counters (``SerialRig.stats``) whose growth during an entry is recorded as a ``"link"`` event.
LINK_COUNTERS = ("retries", "damaged", "reconnects")


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """How a run measures: its exposure, how often a fresh reference, how many saturation retries.

    ``exposure_ms`` is the exposure of the lamp reference, and of every
    reading unless ``exposure`` (an :class:`~gonio.acquisition.exposure.ExposureSpec`)
    says otherwise (None: fixed at ``exposure_ms``).  ``move_seconds`` is
    the plan's estimate of its moves, for the rig time a session reports.
    """

    exposure_ms: float
    reference_every: int = DEFAULT_REFERENCE_EVERY
    saturation_retries: int = DEFAULT_SATURATION_RETRIES
    #: Take a lamp-off exposure at the first calibration and check it against the rig's dark level.
    dark_check: bool = True
    #: The rig's sensor noise figures, for each reading's standard deviation (``RigModel.sensor``).
    sensor: SensorModel = dataclasses.field(default_factory=SensorModel.default)
    exposure: ExposureSpec | None = None
    move_seconds: float | None = None

    def exposure_spec(self):
        """The run's :class:`~gonio.acquisition.exposure.ExposureSpec` (fixed at ``exposure_ms`` when none)."""
        return self.exposure if self.exposure is not None else ExposureSpec.fixed(self.exposure_ms)


def _first_line(text):
    return str(text).splitlines()[0] if str(text) else ""


class RunLoop:
    """One session of a run on its device (see the module's docstring for the steps).

    Parameters
    ----------
    store : gonio.acquisition.store.Store
    recorder : gonio.acquisition.recorder.RunRecorder
        Stores the events and state changes and tells the listeners.
    device_factory : callable
        ``device_factory(device)`` -> an unconnected device for ``live.device_name``.
    live : gonio.acquisition.live_run.LiveRun
        The run's requests and counters (its state is stored in it too).
    entries : list of dict
        The plan's entries, in plan order (the stored ones are skipped).
    settings : RunSettings
    """

    def __init__(self, store, recorder, device_factory, live, entries, settings):
        self.store = store
        self.recorder = recorder
        self.device_factory = device_factory
        self.live = live
        self.entries = entries
        self.settings = settings
        self.device = None
        self.writer = None
        self.calibration = None
        self.recalibrate = False  # the lamp may have drifted while paused
        self.since_reference = 0
        self.link = None
        self.policy = None

    # ------------------------------------------------------------------ the session

    def run(self):
        """Measure the run's unmeasured entries and store the state it ends in (an error fails the run)."""
        live = self.live
        end_state, reason = RunState.COMPLETED, None
        self.writer = ReadingWriter(self.store, live.run_id, functools.partial(self.recorder.reading, live))
        try:
            self._open()
            self.calibration = self._calibrate(self.settings.dark_check, "start")
            aborted = self._measure_entries()
            self.writer.drain()
            end_state, reason = self._stop_after_abort() if aborted else self._check_complete()
        except (DeviceError, CalibrationError) as error:
            end_state, reason = self._device_failed(error)
        except Exception as error:  # a bug or a store failure: never leave the run "running"
            end_state, reason = self._internal_failure(error)
        finally:
            self._close(end_state, reason)

    def _open(self):
        live, settings = self.live, self.settings
        self.device = self.device_factory(live.device_name)
        self.device.connect()
        info = self.device.identify()
        self.recorder.event(live.run_id, EventKind.CONNECTED,
                            {"device": live.device_name, "identity": info,
                             "exposure_ms": settings.exposure_ms, "resume_at": live.done,
                             "policy": settings.exposure_spec().describe()})
        self.device.home()
        self.device.set_lamp(True)

    def _measure_entries(self):
        """Every entry not stored yet, in plan order; True when an abort stopped the walk."""
        live = self.live
        measured = self.store.measured_entries(live.run_id)
        todo = [int(e["cell"]) for e in self.entries if int(e["entry"]) not in measured]
        self.policy = live.exposure_policy = ExposurePolicy(self.settings.exposure_spec(), len(todo), cells=todo)
        self.link = self._link_trouble(None)
        for entry in self.entries:
            index = int(entry["entry"])
            if index in measured:
                continue
            if self._check_control():
                return True
            self._refresh_reference()
            pose = Pose.from_degrees(entry["pose_deg"])
            self.policy.begin_entry(entry["pose_deg"], entry["cell"])
            self.device.move_to(pose)
            if live.abort_requested:
                return True
            self._take(entry, index, pose)
        return False

    def _take(self, entry, index, pose):
        """Measure at the pose reached and queue the reading with its reflectance and the reflectance's
        standard deviation (both None when saturated).

        A reading at or below dark in a channel is stored as measured (a
        reflectance <= 0 there, its sigma from the read noise) and counted
        in ``live.dim_readings``.
        """
        reading = self._measure()
        self.link = self._link_trouble(index)
        rho, sigma = calibrated(reading, self.calibration, cos_theta_i(pose), self.settings.sensor)
        if rho is None:
            self.live.saturated_readings += 1
        elif min(rho) <= 0.0:
            self.live.dim_readings += 1
        self.writer.put(reading_args(index, int(entry["cell"]), list(entry["pose_deg"]), reading), rho, sigma)
        self.since_reference += 1

    # ------------------------------------------------------------------ the steps

    def _check_control(self):
        """Between steps: honour an abort (returns True) or a pause (waits here)."""
        live = self.live
        if live.abort_requested:
            return True
        if not live.pause_requested:
            return False
        self.writer.drain()  # the readings taken so far are committed before the run reports itself paused
        with live.condition:
            if live.abort_requested:
                return True
            if not live.pause_requested:
                return False
            self.recorder.set_state(live.run_id, RunState.PAUSED, RunState.RUNNING, live=live)
            live.condition.notify_all()
            live.condition.wait_for(lambda: live.abort_requested or not live.pause_requested)
            if live.abort_requested:
                return True
            self.recorder.set_state(live.run_id, RunState.RUNNING, RunState.PAUSED, live=live)
            live.condition.notify_all()  # resume() waits to see the run running again
        self.recalibrate = True
        return False

    def _refresh_reference(self):
        """A fresh lamp reference after a pause, or after ``reference_every`` readings."""
        every = self.settings.reference_every
        if self.recalibrate or (every and self.since_reference >= every):
            why = "resume" if self.recalibrate else "drift"
            self.calibration = self._calibrate(False, why)
            self.recalibrate = False
            self.since_reference = 0

    def _calibrate(self, dark, why):
        live = self.live
        calibration = Calibration.take(self.device, self.settings.exposure_ms, dark=dark,
                                       **self.settings.exposure_spec().reference_target())
        ref = calibration.reference
        record = {"exposure_ms": ref.exposure_ms, "gain": ref.gain, "counts": list(ref.counts),
                  "dark": ref.dark, "full_well": ref.full_well, "time": ref.time,
                  "after_readings": live.done, "why": why}
        if calibration.dark is not None:
            record["dark_counts"] = list(calibration.dark.counts)
            record["dark_residual"] = [float(x) for x in calibration.dark_residual]
        self.store.add_calibration(live.run_id, ref.exposure_ms, ref.gain, list(ref.counts), ref.dark,
                                   time=ref.time)
        self.recorder.event(live.run_id, EventKind.CALIBRATION, record)
        live.calibrations += 1
        if self.policy is not None:
            self.policy.forget()  # after a reference the next entry starts with a pre-exposure
        return calibration

    def _measure(self):
        """The entry's reading at the exposure the policy chooses; saturated, again at a quarter (bounded).

        Fixed exposure: one reading at the run's exposure, again at a
        quarter of it while saturated (at most ``saturation_retries`` times).
        Auto: a pre-exposure first where nothing predicts the entry, a
        longer re-measure when too dark, within the run's time budget
        (:mod:`gonio.acquisition.exposure`).
        """
        return expose_entry(self.device.measure, self.policy, self.settings.saturation_retries,
                            self._count_saturation_retry)

    def _count_saturation_retry(self):
        self.live.saturation_retries += 1

    def _exposure_event(self):
        """An event ``"exposure"`` with what the session's exposures were and the rig time they took."""
        if self.policy is None:
            return
        record = dict(self.policy.counters(), policy=self.settings.exposure_spec().describe())
        moves = self.settings.move_seconds
        record["rig_seconds"] = None if moves is None else moves + record["exposure_seconds"]
        self.recorder.event(self.live.run_id, EventKind.EXPOSURE, record)

    def _link_trouble(self, entry):
        """Record an event ``"link"`` when the entry's exchanges needed retries; returns the new counters.

        A driver that keeps ``stats`` (SerialRig does) retries a garbled or
        lost reply by itself; the run goes on, but a lab wants to see a
        flaky cable before it fails, so each entry that needed it is noted
        with what happened (``entry`` None: only read the counters).
        """
        stats = getattr(self.device, "stats", None)
        if stats is None:
            return None
        now = {key: int(stats.get(key, 0)) for key in LINK_COUNTERS}
        before = self.link
        if before is not None and now != before:
            self.recorder.event(self.live.run_id, EventKind.LINK,
                                {"entry": entry, **{key: now[key] - before[key] for key in LINK_COUNTERS}})
        return now

    # ------------------------------------------------------------------ how it ends

    def _stop_after_abort(self):
        live = self.live
        if live.shutting_down:
            end = RunState.INTERRUPTED, "the service shut down"
        else:
            end = RunState.ABORTED, live.abort_reason or "aborted by the user"
        try:
            self.device.stop()
        except DeviceError as error:
            self.recorder.event(live.run_id, EventKind.FAULT,
                                {"error": type(error).__name__, "message": str(error),
                                 "while": "stopping after abort"})
        return end

    def _check_complete(self):
        missing = len(self.entries) - len(self.store.measured_entries(self.live.run_id))
        if missing > 0:  # cannot happen unless the store lost rows: say so rather than complete
            return RunState.FAILED, f"{missing} plan entries have no stored reading"
        return RunState.COMPLETED, None

    def _device_failed(self, error):
        live = self.live
        self.recorder.event(live.run_id, EventKind.FAULT,
                            {"error": type(error).__name__, "message": str(error),
                             "transcript": list(getattr(error, "transcript", ())), "entry_done": live.done})
        if self.device is not None:
            try:
                self.device.stop()
            except Exception:
                pass
        return RunState.FAILED, f"{type(error).__name__}: {_first_line(error)}"

    def _internal_failure(self, error):
        log.exception("run %s failed", self.live.run_id)
        self.recorder.event(self.live.run_id, EventKind.FAULT,
                            {"error": type(error).__name__, "message": str(error), "internal": True})
        return RunState.FAILED, f"internal error: {type(error).__name__}: {_first_line(error)}"

    def _close(self, end_state, reason):
        """Commit what is queued, lamp off, close the device, store the end state."""
        live = self.live
        try:
            self.writer.drain()  # what was measured before an abort or a fault is kept
        except Exception as error:
            if end_state != RunState.FAILED:
                end_state, reason = RunState.FAILED, f"internal error: {type(error).__name__}: {_first_line(error)}"
        self.writer.close()
        try:
            self._exposure_event()
        except Exception:
            log.exception("could not record the exposures of run %s", live.run_id)
        if self.device is not None:
            try:
                self.device.set_lamp(False)
            except Exception:
                pass
            try:
                self.device.close()
            except Exception:
                pass
        try:
            self.recorder.set_state(live.run_id, end_state, live.state, reason=reason, live=live)
        except Exception:
            log.exception("could not record the end of run %s", live.run_id)
