"""gonio plans as Bluesky plans: :func:`brdf_scan` measures a gonio plan on any ophyd-async rig, :func:`brdf_fly`
on a gonio rig's flyer at the rig's own pace.

A lab that runs its hardware with Bluesky keeps its ``RunEngine``, its
devices and its document consumers, and gets gonio's sparse BRDF plan::

    from bluesky import RunEngine
    from gonio.acquisition.plan import Plan
    from gonio.bluesky.callback import GonioCallback
    from gonio.bluesky.plans import brdf_scan

    RE = RunEngine(context_managers=[])
    rig = ...                                   # four Movables (degrees) and a detector, e.g. connect_rig(url)
    callback = GonioCallback("runs.sqlite", reference="glossy-plastic", output="table.binary")
    RE(brdf_scan(Plan.load("plan.json"), rig.axes, rig.detector, lamp=rig.lamp), callback)
    print(callback.result.metrics)

The plan does what gonio's own run loop (:mod:`gonio.acquisition.run_loop`)
does, with gonio's plain functions, so the readings are the same:

1. opens a run whose start document carries the gonio plan
   (``md["gonio"]``: the plan file's dict, the exposure policy, the sensor
   model, the data keys of every value a consumer needs), so a consumer
   needs nothing else; given the ``lamp``, it takes a lamp-off exposure
   checked against the rig's dark level (``dark_check``, as ``gonio
   acquire`` does: a light leak fails the run) and lights the lamp;
2. takes a white reference (the detector's ``mode`` ``"reference"``) into the
   stream ``"reference"``, again every ``references_every`` readings and
   after the scan was held more than :data:`REFERENCE_GAP_S` (a pause: the
   lamp may have drifted meanwhile);
3. for every entry in plan (tour) order, unless in ``skip``: a
   ``checkpoint``, then the axes that change are set together (one
   :class:`~gonio.bluesky.scan_point.ArmPose` set, with the exposure,
   waited for), then the detector is exposed as gonio's
   :class:`~gonio.acquisition.exposure.ExposurePolicy` chooses (fixed, or
   auto: pre-exposure, longer when dark, a quarter when saturated, within
   the plan's time budget); only the kept exposure becomes an event of the
   stream ``"primary"``: the detector's counts, dark, full well, gain and
   saturation, the axes' readbacks, and a soft device
   (:class:`~gonio.bluesky.scan_point.ScanPoint`) with the entry, its cell, the exposure, the status flags, the
   calibrated reflectance (:func:`gonio.devices.calibration.reflectance`)
   and its standard deviation (:func:`gonio.devices.sensor.reflectance_sigma`);
4. closes the run.

Pause and resume are the RunEngine's: ``RE.request_pause()`` (deferred:
at the next entry's checkpoint), Ctrl-C, then ``RE.resume()``.  A pause in
the middle of an entry rewinds to its checkpoint and measures that entry
again, so a consumer may see an entry twice;
:class:`~gonio.bluesky.callback.GonioCallback` keeps the first and the
store never holds a reading twice.  To go on with a run after the process
died: ``brdf_scan(plan, ..., skip=callback.measured_entries())`` with a
callback opened on that run (``GonioCallback(store, run_id=ID)``).

What the devices must offer (H4's :func:`gonio.bluesky.rig_devices.connect_rig`
gives both; any ophyd-async devices with these names work):

- ``axes``: four ``Movable`` s taking degrees, as a mapping or an object
  with the attributes ``light_azimuth``, ``light_elevation``,
  ``sensor_azimuth``, ``sensor_elevation``, or a sequence in that order.
  The axes that change are set in the same step of the event loop and
  waited for together, so a rig that moves its arms with one command (as
  protocol v1 does) can gather them into one move.
- ``detector``: ``Triggerable`` and ``Readable``, with signals
  ``exposure_ms`` and ``mode`` (``"sample"`` / ``"reference"``) to set, and
  ``counts_r``, ``counts_g``, ``counts_b``, ``dark``, ``full_well``,
  ``gain`` and ``saturated`` in its reading.
"""

from __future__ import annotations

import time

from ..acquisition.estimate import DEFAULT_EXPOSURE_MS
from ..acquisition.exposure import ExposurePolicy, exposure_options
from ..acquisition.run_loop import DEFAULT_REFERENCE_EVERY, DEFAULT_SATURATION_RETRIES
from ..devices.base import AXES, Pose, Reading
from ..devices.calibration import Calibration, check_dark, reference_exposure
from ..devices.kinematics import cos_theta_i
from ..devices.ophyd_config import BlueskyMissing, require_bluesky
from ..devices.protocol import Flag
from ..devices.sensor import calibrated
from .scan_args import (
    DETECTOR_READINGS,
    DETECTOR_SIGNALS,
    ScanError,
    as_plan,
    check_detector,
    check_options,
    four_axes,
    positive_int,
)

__all__ = ["DEFAULT_CHUNK", "DETECTOR_READINGS", "DETECTOR_SIGNALS", "PRIMARY", "REFERENCE", "REFERENCE_GAP_S",
           "BlueskyMissing", "ScanError", "brdf_fly", "brdf_scan", "require_bluesky"]

#: The stream of the readings, and the stream of the white references.
PRIMARY = "primary"
REFERENCE = "reference"
#: A fresh white reference before an entry when this many seconds passed since the last reading (a pause).
REFERENCE_GAP_S = 30.0
#: The detector's ``mode`` values.
SAMPLE_MODE, REFERENCE_MODE = "sample", "reference"
#: The version of the start document's ``md["gonio"]`` layout.
MD_VERSION = 1


try:
    from bluesky.preprocessors import finalize_wrapper
    from bluesky.utils import Msg
except ImportError as _error:  # the optional extra is not installed
    raise BlueskyMissing(_error) from _error


#: The status groups of the scan's moves, its other settings and its triggers.
_MOVE, _SETUP, _TRIGGER = "gonio-move", "gonio-setup", "gonio-trigger"


class _Scan:
    """What one ``brdf_scan`` knows: its plan, devices and settings, and the state of its readings."""

    plan_name = "brdf_scan"

    def __init__(self, plan, axes, detector, md, references_every, exposure, skip, saturation_retries, sensor,
                 name, lamp, dark_check=True):
        self.plan = plan
        self.lamp = lamp
        self.dark_check = bool(dark_check)
        self.axes = axes
        self.detector = detector
        head = {key: value for key, value in plan.to_dict().items() if key != "entries"}
        self.spec = exposure_options({} if exposure is None else {"exposure": exposure}, head, DEFAULT_EXPOSURE_MS)
        self.references_every = references_every
        self.retries = saturation_retries
        self.sensor = sensor
        self.name = name
        self.todo = [entry for entry in plan.entries if entry["entry"] not in skip]
        self.skipped = len(plan) - len(self.todo)
        self.user_md = dict(md or {})
        self.keys = {} if detector is None else {name: getattr(detector, name).name for name in DETECTOR_READINGS}
        self.readable_axes = [axis for axis in axes if callable(getattr(axis, "read", None))]

    # ------------------------------------------------------------------ documents

    def start_md(self, point, reference_point):
        """The start document's metadata: the user's over the scan's, ``md["gonio"]`` for consumers."""
        keys = {"detector": dict(self.keys), "point": point.keys(), "reference": reference_point.keys()}
        return self.run_md(keys, [axis.name for axis in self.axes], [self.detector.name], point.entry.name)

    def run_md(self, keys, motors, detectors, entry_key, **plan_args):
        """The start document's metadata from the scan's ``keys`` (``md["gonio"]["keys"]``) and devices."""
        md = {
            "plan_name": self.plan_name,
            "plan_args": {"rate": float(self.plan.rate), "seed": int(self.plan.seed), "entries": len(self.plan),
                          "skip": self.skipped, "references_every": self.references_every,
                          "exposure": self.spec.describe(), **plan_args},
            "num_points": len(self.todo),
            "num_intervals": max(len(self.todo) - 1, 0),
            "motors": motors,
            "detectors": detectors,
            "hints": {"dimensions": [([entry_key], PRIMARY)]},
            "gonio": {"version": MD_VERSION, "plan": self.plan.to_dict(), "sensor": self.sensor.as_dict(),
                      "exposure": self.spec.describe(), "references_every": self.references_every,
                      "saturation_retries": self.retries, "keys": keys, "axes": list(AXES)},
        }
        md.update(self.user_md)
        return md

    def reading(self, values):
        """A gonio :class:`~gonio.devices.base.Reading` from the detector's reading dict."""
        k = self.keys
        saturated = bool(values[k["saturated"]]["value"])
        return Reading(counts=tuple(float(values[k[f"counts_{c}"]]["value"]) for c in "rgb"),
                       dark=float(values[k["dark"]]["value"]), full_well=float(values[k["full_well"]]["value"]),
                       exposure_ms=self.exposure, gain=int(values[k["gain"]]["value"]),
                       flags=Flag.SATURATED if saturated else Flag.NONE,
                       time=float(values[k["counts_r"]].get("timestamp", time.time())))

    # ------------------------------------------------------------------ the plan
    #
    # Messages are yielded as they are, not through bluesky.plan_stubs: each stub call formats the
    # Python stack (to warn of a stub never iterated), which costs more than the RunEngine's own
    # handling of the message and would halve the readings per second.

    def run(self):
        from .scan_point import ArmPose, ReferencePoint, ScanPoint

        point, reference_point = ScanPoint(name=self.name), ReferencePoint(name=f"{self.name}_reference")
        pose = ArmPose(self.axes, name=f"{self.name}_pose", exposure=self.detector.exposure_ms)
        self.exposure = None
        yield Msg("open_run", **self.start_md(point, reference_point))
        lamp_off = None
        if self.lamp is not None and self.dark_check:
            lamp_off = yield from self.lamp_off_reading()  # and the lamp on again
        elif self.lamp is not None:
            yield Msg("set", self.lamp, True, group=_SETUP)
            yield Msg("wait", None, group=_SETUP)
        self.references = 0
        calibration = yield from self.take_reference(reference_point, lamp_off)
        policy = ExposurePolicy(self.spec, len(self.todo), cells=[int(e["cell"]) for e in self.todo])
        since = 0
        last = time.monotonic()
        readables = [self.detector, *self.readable_axes]
        for entry in self.todo:
            yield Msg("checkpoint")
            if (self.references_every and since >= self.references_every) or time.monotonic() - last > REFERENCE_GAP_S:
                calibration = yield from self.take_reference(reference_point)
                policy.forget()
                since = 0
            pose_deg = [float(a) for a in entry["pose_deg"]]
            policy.begin_entry(pose_deg, entry["cell"])
            exposure = policy.first()
            if exposure != self.exposure:  # the exposure is set with the move, in one message
                yield Msg("set", pose, [*pose_deg, exposure], group=_MOVE)
                self.exposure = exposure
            else:
                yield Msg("set", pose, pose_deg, group=_MOVE)
            yield Msg("wait", None, group=_MOVE)
            reading = yield from self.measure(policy, exposure, readables)
            rho, sigma = calibrated(reading, calibration, cos_theta_i(Pose.from_degrees(pose_deg)), self.sensor)
            point.put(entry=entry["entry"], cell=entry["cell"], exposure_ms=reading.exposure_ms,
                      flags=int(reading.flags), reflectance=rho, sigma=sigma)
            yield Msg("read", point)
            yield Msg("save")
            since += 1
            last = time.monotonic()
        yield Msg("close_run")

    def set_exposure(self, exposure, group):
        """Set the detector's exposure (in ``group``, not waited for) unless it is set already."""
        if exposure != self.exposure:
            yield Msg("set", self.detector.exposure_ms, exposure, group=group)
            self.exposure = exposure

    def lamp_off_reading(self):
        """A sample exposure with the lamp off, checked against the rig's dark level
        (:func:`~gonio.devices.calibration.check_dark`: CalibrationError, the run fails); the lamp is lit
        again afterwards.  Its counts go with the first reference's event."""
        detector = self.detector
        yield Msg("set", self.lamp, False, group=_SETUP)
        yield Msg("set", detector.mode, SAMPLE_MODE, group=_SETUP)
        yield from self.set_exposure(self.spec.exposure_ms, _SETUP)
        yield Msg("wait", None, group=_SETUP)
        yield Msg("trigger", detector, group=_TRIGGER)
        yield Msg("wait", None, group=_TRIGGER)
        reading = self.reading((yield Msg("read", detector)))  # outside an event bundle: no event
        yield Msg("set", self.lamp, True, group=_SETUP)
        yield Msg("wait", None, group=_SETUP)
        check_dark(reading)
        return reading

    def take_reference(self, reference_point, lamp_off=None):
        """A white reference into the stream ``"reference"`` (with the ``lamp_off`` reading's counts checked
        before it, if any); its :class:`Calibration`.

        With the automatic exposure the reference is first read at the plan's exposure outside an event
        bundle, then, as :meth:`Calibration.take <gonio.devices.calibration.Calibration.take>` does, again
        at the exposure that reaches the policy's target share of full well: that one is the stream's."""
        detector = self.detector
        yield Msg("set", detector.mode, REFERENCE_MODE, group=_SETUP)
        yield from self.set_exposure(self.spec.exposure_ms, _SETUP)
        yield Msg("wait", None, group=_SETUP)
        yield Msg("trigger", detector, group=_TRIGGER)
        yield Msg("wait", None, group=_TRIGGER)
        target = self.spec.reference_target()
        if target:
            probe = self.reading((yield Msg("read", detector)))  # outside an event bundle: no event
            longer = reference_exposure(probe, target["target"], target["max_exposure_ms"])
            if longer is not None:
                yield from self.set_exposure(longer, _SETUP)
                yield Msg("wait", None, group=_SETUP)
                yield Msg("trigger", detector, group=_TRIGGER)
                yield Msg("wait", None, group=_TRIGGER)
        reference_point.put(exposure_ms=self.exposure, index=self.references,
                            lamp_off=None if lamp_off is None else lamp_off.counts)
        yield Msg("create", name=REFERENCE)
        values = yield Msg("read", detector)
        yield Msg("read", reference_point)
        yield Msg("save")
        yield Msg("set", detector.mode, SAMPLE_MODE, group=_SETUP)
        yield Msg("wait", None, group=_SETUP)
        self.references += 1
        return Calibration(self.reading(values))  # CalibrationError if saturated or dark: the run fails

    def measure(self, policy, exposure, readables):
        """The entry's kept reading at ``exposure`` (set already) and after; its event bundle left open
        with the detector and the axes read (a re-measure drops its bundle)."""
        tries = 0
        while True:
            yield Msg("trigger", self.detector, group=_TRIGGER)
            yield Msg("wait", None, group=_TRIGGER)
            yield Msg("create", name=PRIMARY)
            reading = self.reading((yield Msg("read", *readables)))
            exposure = policy.next(reading, tries < self.retries)
            if exposure is None:
                policy.keep(reading)
                return reading
            if reading.saturated:
                tries += 1
            yield Msg("drop")
            yield from self.set_exposure(exposure, _SETUP)
            yield Msg("wait", None, group=_SETUP)


class _FlyScan(_Scan):
    """What one ``brdf_fly`` knows: a :class:`_Scan` whose entries a flyer measures chunk by chunk."""

    plan_name = "brdf_fly"

    def __init__(self, plan, flyer, md, references_every, exposure, skip, saturation_retries, sensor, lamp, chunk,
                 dark_check):
        self.flyer = flyer
        self.chunk = chunk
        super().__init__(plan, (), None, md, references_every, exposure, skip, saturation_retries, sensor, "", lamp,
                         dark_check)

    def run(self):
        from .flyer import FlyChunk

        flyer = self.flyer
        keys = flyer.keys()
        yield Msg("open_run", **self.run_md(keys, [flyer.name], [flyer.name], keys["point"]["entry"],
                                            chunk=self.chunk))
        if self.lamp is not None:
            yield Msg("set", self.lamp, True, group=_SETUP)
            yield Msg("wait", None, group=_SETUP)
        policy = ExposurePolicy(self.spec, len(self.todo), cells=[int(e["cell"]) for e in self.todo])
        every, since, references = self.references_every, 0, 0
        last = None
        start = 0
        while start < len(self.todo):
            yield Msg("checkpoint")
            fresh = last is None or (every and since >= every) or time.monotonic() - last > REFERENCE_GAP_S
            if fresh:
                since = 0
            size = self.chunk if not every else min(self.chunk, every - since)
            part = self.todo[start:start + size]
            chunk = FlyChunk(part, policy, self.retries, self.spec.exposure_ms if fresh else None, references,
                             self.sensor, dark_check=self.dark_check and references == 0)
            yield Msg("prepare", flyer, chunk, group=_SETUP)
            yield Msg("wait", None, group=_SETUP)
            yield Msg("kickoff", flyer, group=_TRIGGER)
            yield Msg("wait", None, group=_TRIGGER)
            yield Msg("complete", flyer, group=_TRIGGER)
            yield Msg("wait", None, group=_TRIGGER)
            yield Msg("collect", flyer, stream=False, return_payload=False)
            references += bool(fresh)
            since += len(part)
            start += len(part)
            last = time.monotonic()
        yield Msg("close_run")


def brdf_scan(plan, axes, detector, *, lamp=None, md=None, references_every=DEFAULT_REFERENCE_EVERY, exposure=None,
              skip=(), saturation_retries=DEFAULT_SATURATION_RETRIES, sensor=None, name="gonio", dark_check=True):
    """A Bluesky plan measuring gonio ``plan`` on ``axes`` and ``detector`` (see the module's docstring).

    Parameters
    ----------
    plan : Plan, path or dict
        The gonio plan (``gonio plan -o PLAN.json``), its entries in measurement order.
    axes
        The four axes (degrees): a mapping or an object with ``light_azimuth``, ``light_elevation``,
        ``sensor_azimuth``, ``sensor_elevation``, or a sequence in that order.
    detector
        A triggerable detector with the signals :data:`DETECTOR_SIGNALS` and :data:`DETECTOR_READINGS`.
    lamp : Movable, optional
        The rig's lamp (``RigDevices.lamp``): set ``True`` once the run is open, before the first reference.
    md : dict, optional
        Metadata for the start document (over the scan's own).
    references_every : int
        A fresh white reference after this many readings (0: only at the start and after a pause).
    exposure : "auto" or float, optional
        Overrides the plan's exposure policy (a fixed exposure in ms, or ``"auto"``).
    skip : iterable of int
        Plan entry numbers not to measure (those a store already holds, to go on with a run).
    saturation_retries : int
        How many times a saturated reading is taken again at a quarter of the exposure.
    sensor : :class:`~gonio.devices.sensor.SensorModel`, optional
        The sensor's noise figures for each reading's sigma (default: the plan's rig's).
    name : str
        Name of the soft device of the scan's own values (the data keys ``NAME-entry``, ...).
    dark_check : bool
        With a ``lamp``: before the first reference, a sample exposure with the lamp off, checked against the
        rig's dark level (a light leak fails the run, as ``gonio acquire``'s check does); its counts go with
        the first reference's event (``NAME_reference-lamp_off_r``, ...).

    Returns
    -------
    generator
        The plan: ``RE(brdf_scan(...), callback)``.  The arguments are checked now
        (:class:`ScanError`, :class:`~gonio.acquisition.plan_file.PlanError`), not when the RunEngine runs it.
    """
    require_bluesky()
    plan = as_plan(plan)
    axes = four_axes(axes)
    check_detector(detector)
    args = check_options(plan, md, references_every, exposure, skip, saturation_retries, sensor, lamp)
    md, references_every, exposure, skip, saturation_retries, sensor, lamp = args
    scan = _Scan(plan, axes, detector, md, references_every, exposure, skip, saturation_retries, sensor, name, lamp,
                 dark_check)
    return scan.run()


#: Entries a flyer measures per chunk: between two checkpoints (where a deferred pause stops) and two pages.
DEFAULT_CHUNK = 100


def brdf_fly(plan, flyer, *, lamp=None, md=None, references_every=DEFAULT_REFERENCE_EVERY, exposure=None, skip=(),
             saturation_retries=DEFAULT_SATURATION_RETRIES, sensor=None, chunk=DEFAULT_CHUNK, dark_check=True):
    """A Bluesky fly scan of gonio ``plan``: ``flyer`` measures it ``chunk`` entries at a time.

    The same readings, streams and metadata as :func:`brdf_scan` (a consumer
    such as :class:`~gonio.bluesky.callback.GonioCallback` takes either),
    at the rig's own pace: per chunk the RunEngine handles seven messages
    (checkpoint, prepare, kickoff, complete, their waits, collect) and
    emits one ``EventPage`` of readings, instead of nine messages per
    reading.  ``flyer`` is a :class:`~gonio.bluesky.flyer.RigFlyer`
    (``connect_rig(url).flyer``).  A white reference is taken at the start,
    after ``references_every`` readings (chunks end there) and after the
    scan was held more than :data:`REFERENCE_GAP_S`.

    Pause and resume: ``RE.request_pause()`` stops at the next chunk's
    checkpoint; an immediate pause (Ctrl-C) measures the chunk in progress
    again after ``RE.resume()`` (its readings were never emitted).  On
    hardware keep ``chunk`` at a few minutes of rig time; however the scan
    ends (``RE.abort()``, ``RE.stop()``, an error), a chunk still running
    stops after the entry in progress (``Msg("stop", flyer)``).  Going on after
    the process died: ``skip=callback.measured_entries()``, as for
    :func:`brdf_scan`.  The first reference comes with the lamp-off dark check
    (``dark_check``, through the rig's driver, with or without ``lamp``).
    The other arguments are :func:`brdf_scan`'s.
    """
    require_bluesky()
    plan = as_plan(plan)
    for method in ("prepare", "kickoff", "complete", "collect_pages", "describe_collect", "keys"):
        if not callable(getattr(flyer, method, None)):
            raise ScanError(f"flyer {type(flyer).__name__} has no {method}(); brdf_fly takes a gonio RigFlyer "
                            "(connect_rig(url).flyer)")
    chunk = positive_int(chunk, "chunk", 1)
    args = check_options(plan, md, references_every, exposure, skip, saturation_retries, sensor, lamp)
    # however the scan ends (an abort, RE.stop(), an error), a chunk still running stops after its entry
    return finalize_wrapper(_FlyScan(plan, flyer, *args, chunk, dark_check).run(), _stop(flyer))


def _stop(device):
    yield Msg("stop", device)
