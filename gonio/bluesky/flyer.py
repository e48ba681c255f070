"""A protocol-v1 rig as a Bluesky flyer: the rig measures a chunk of plan entries, the RunEngine emits them as pages.

A step scan (:func:`~gonio.bluesky.plans.brdf_scan`) costs the RunEngine
about nine messages per reading (checkpoint, set, wait, trigger, wait,
create, read, read, save) and ophyd-async a status per set and trigger:
on the simulator that is several times what the rig's own exchanges take
(``gonio bench bluesky``).  Bluesky's answer for fast acquisition is the
flyer: the hardware runs a sequence by itself and the RunEngine collects
its data afterwards as ``EventPage`` documents.  :class:`RigFlyer` is that
for a gonio rig::

    devices = call_in_bluesky_event_loop(connect_rig(url))
    RE(brdf_fly(plan, devices.flyer, lamp=devices.lamp), callback)

For every chunk of entries :func:`~gonio.bluesky.plans.brdf_fly` sends
``prepare(FlyChunk)``, ``kickoff``, ``complete`` and ``collect``; the flyer
then does on the rig what gonio's own run loop does for each entry: the
move (``MOVE`` and ``STATUS`` polls, the reach checked first), the
exposures the plan's :class:`~gonio.acquisition.exposure.ExposurePolicy`
chooses (:func:`~gonio.acquisition.exposure.expose_entry`), the calibrated
reflectance and its sigma (:func:`~gonio.devices.sensor.calibrated`), and
a white reference (``REF``) first when the chunk asks for one.  A chunk runs
as one call of the link (:class:`~gonio.bluesky.rig_devices.RigLink`): in
its I/O thread on hardware, so the event loop stays free, or in the loop
itself on the simulator.

Two streams, as ``brdf_scan``'s, with the same fields (one data key per
value: ``NAME-counts_r``, ``NAME-entry``, ``NAME-light_azimuth``, ...):
``"primary"`` (a reading per entry: counts, dark, full well, gain,
saturation, entry, cell, kept exposure, flags, reflectance and sigma, the
four axes' positions) and ``"reference"``.  :meth:`RigFlyer.keys` is the
``md["gonio"]["keys"]`` a consumer (:class:`~gonio.bluesky.callback.GonioCallback`)
reads them by.

A chunk that is not collected (a pause or an abort while it ran) is
measured again from its start after a resume, its policy rewound to where
the chunk began (:meth:`FlyChunk.rewind_policy`), so no reading is emitted
twice and the exposure budget is spent as if measured once.  ``stop()``
ends a chunk after the entry
in progress and fails it (none of its readings emitted).
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field

from ..devices.ophyd_config import BlueskyMissing

try:
    from ophyd_async.core import AsyncStatus, StoppedError
except ImportError as error:  # the optional extra is not installed
    raise BlueskyMissing(error) from error

from ..acquisition.exposure import ExposurePolicy, expose_entry
from ..devices.base import AXES, Pose
from ..devices.calibration import Calibration
from ..devices.kinematics import cos_theta_i
from ..devices.sensor import SensorModel, calibrated
from .errors import RigRejectedError
from .scan_point import CHANNELS

__all__ = ["FlyChunk", "RigFlyer", "PRIMARY", "REFERENCE"]

PRIMARY, REFERENCE = "primary", "reference"
_NAN = math.nan

#: The primary stream's values: ``(field, dtype, units)``.
PRIMARY_FIELDS = (
    *((f"counts_{c}", "number", "counts") for c in CHANNELS),
    ("dark", "number", "counts"), ("full_well", "number", "counts"), ("gain", "integer", None),
    ("saturated", "boolean", None),
    ("entry", "integer", None), ("cell", "integer", None), ("exposure_ms", "number", "ms"), ("flags", "integer", None),
    *((f"reflectance_{c}", "number", "1/sr") for c in CHANNELS),
    *((f"sigma_{c}", "number", "1/sr") for c in CHANNELS),
    *((axis, "number", "deg") for axis in AXES),
)
#: The reference stream's values (Bluesky wants the two streams' data keys apart: ``NAME-reference_counts_r``, ...).
REFERENCE_FIELDS = tuple((f"reference_{name}", dtype, units) for name, dtype, units in (
    *((f"counts_{c}", "number", "counts") for c in CHANNELS),
    ("dark", "number", "counts"), ("full_well", "number", "counts"), ("gain", "integer", None),
    ("saturated", "boolean", None), ("exposure_ms", "number", "ms"), ("index", "integer", None),
    *((f"lamp_off_{c}", "number", "counts") for c in CHANNELS),
))


@dataclass
class FlyChunk:
    """What one ``prepare`` gives the flyer: the entries to measure and how.

    ``entries`` are plan entries (dicts with ``entry``, ``cell``,
    ``pose_deg``) in measurement order; ``policy`` the scan's exposure
    policy (shared across chunks, advanced by each); ``retries`` the
    saturation retries per entry; ``reference_exposure_ms`` a white reference
    to take before the first entry (None: measure on the last one);
    ``reference_index`` its number in the scan; ``sensor`` the noise figures
    of each reading's sigma (None: the flyer's); ``dark_check`` a lamp-off
    exposure with that reference, checked against the rig's dark level
    (:func:`~gonio.devices.calibration.check_dark`).
    """

    entries: list
    policy: ExposurePolicy
    retries: int
    reference_exposure_ms: float | None = None
    reference_index: int = 0
    sensor: SensorModel | None = None
    dark_check: bool = False
    _policy_start: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self._policy_start = dict(vars(self.policy))

    def rewind_policy(self):
        """Put the policy back where it was when the chunk was made (a chunk measured again after a pause)."""
        vars(self.policy).update(self._policy_start)


class RigFlyer:
    """A gonio rig's moves and exposures as a Bluesky ``Preparable``, ``Flyable``, ``EventPageCollectable``
    and ``Stoppable`` (see the module's docstring).

    ``link`` is the shared :class:`~gonio.bluesky.rig_devices.RigLink` of
    :func:`~gonio.bluesky.rig_devices.connect_rig` (its ``devices.flyer``);
    ``sensor`` the sensor's noise figures for the sigma (default the link's
    rig's).
    """

    def __init__(self, link, sensor: SensorModel | None = None, name: str = "gonio_flyer"):
        self.name = name
        self.parent = None
        self._link = link
        self.sensor = sensor if sensor is not None else link.rig.sensor
        #: The white reference the readings are calibrated by (the last one taken), or None.
        self.calibration: Calibration | None = None
        self._chunk: FlyChunk | None = None
        self._task: asyncio.Task | None = None
        self._pages: dict | None = None
        self._stopping = False

    # ------------------------------------------------------------------ what it emits

    def key(self, field_name):
        return f"{self.name}-{field_name}"

    def keys(self) -> dict:
        """The data keys of each value, in the layout of ``md["gonio"]["keys"]``."""
        return {"detector": {name: self.key(name) for name in ("counts_r", "counts_g", "counts_b", "dark",
                                                                "full_well", "gain", "saturated")},
                "point": {"entry": self.key("entry"), "cell": self.key("cell"),
                          "exposure_ms": self.key("exposure_ms"), "flags": self.key("flags"),
                          "reflectance": [self.key(f"reflectance_{c}") for c in CHANNELS],
                          "sigma": [self.key(f"sigma_{c}") for c in CHANNELS]},
                "reference": {"exposure_ms": self.key("reference_exposure_ms"),
                              "index": self.key("reference_index"),
                              "counts": [self.key(f"reference_counts_{c}") for c in CHANNELS],
                              "dark": self.key("reference_dark"), "gain": self.key("reference_gain"),
                              "lamp_off": [self.key(f"reference_lamp_off_{c}") for c in CHANNELS]},
                "axes": {axis: self.key(axis) for axis in AXES}}

    def _describe(self, fields):
        return {self.key(name): {"source": f"gonio:{self.name}", "dtype": dtype, "shape": [],
                                 **({"units": units} if units else {})} for name, dtype, units in fields}

    def describe_collect(self):
        """Both streams' data keys (Bluesky's doubly nested form: one descriptor per stream)."""
        return {PRIMARY: self._describe(PRIMARY_FIELDS), REFERENCE: self._describe(REFERENCE_FIELDS)}

    # ------------------------------------------------------------------ the flyer protocol

    @AsyncStatus.wrap
    async def prepare(self, chunk: FlyChunk):
        """Take ``chunk`` as the next to measure (a chunk still running from before a pause is ended first)."""
        if not isinstance(chunk, FlyChunk):
            raise TypeError(f"{self.name}: prepare takes a FlyChunk, got {type(chunk).__name__}")
        await self._end_running()
        self._chunk = chunk
        self._pages = None

    @AsyncStatus.wrap
    async def kickoff(self):
        """Start measuring the prepared chunk on the rig; done once it has started."""
        if self._chunk is None:
            raise RuntimeError(f"{self.name}: kickoff before prepare (no chunk of entries to measure)")
        await self._end_running()
        self._stopping = False
        self._pages = None
        chunk = self._chunk
        chunk.rewind_policy()
        self._task = asyncio.get_running_loop().create_task(self._link.call(self._measure, chunk))
        # a chunk abandoned by an abort ends with its error and nobody awaits it: retrieve it, no warning
        self._task.add_done_callback(lambda task: task.cancelled() or task.exception())

    def complete(self) -> AsyncStatus:
        """A status done once the chunk has been measured (failed with the rig's error, if it failed)."""
        return AsyncStatus(self._finish(), name=self.name)

    async def _finish(self):
        if self._task is None:
            raise RuntimeError(f"{self.name}: complete before kickoff")
        task = self._task
        try:
            self._pages, last_deg = await task
        except BaseException:
            self._link.commanded = None  # the arms may be anywhere
            raise
        finally:
            if self._task is task:
                self._task = None
        if last_deg is not None:
            self._link.commanded = last_deg
            self._link.publish(last_deg)

    def collect_pages(self):
        """The measured chunk's pages (reference first, when one was taken); then nothing until the next."""
        pages, self._pages = self._pages or {}, None
        for stream in (REFERENCE, PRIMARY):
            page = pages.get(stream)
            if page is not None and page["time"]:
                yield page

    async def stop(self, success: bool = False):
        """End the running chunk after the entry in progress: its ``complete`` fails (``StoppedError``) and
        none of its readings are emitted."""
        self._stopping = True

    async def _end_running(self):
        task = self._task
        if task is not None and not task.done():
            self._stopping = True
            try:
                await asyncio.shield(task)
            except BaseException:  # an abandoned chunk's error was reported (or not wanted) already
                pass
        self._task = None

    # ------------------------------------------------------------------ on the rig (the link's thread)

    def _measure(self, chunk: FlyChunk):
        """Measure ``chunk`` with the driver's blocking calls; its pages and the last pose (degrees)."""
        driver, rig = self._link.driver, self._link.rig
        reference = None
        if chunk.reference_exposure_ms is not None:
            # CalibrationError (saturated, no signal, a light leak): the scan fails
            self.calibration = Calibration.take(driver, chunk.reference_exposure_ms, dark=chunk.dark_check,
                                                **chunk.policy.spec.reference_target())
            chunk.policy.forget()
            ref, lamp_off = self.calibration.reference, self.calibration.dark
            reference = self._page(REFERENCE_FIELDS)
            values = {"exposure_ms": float(ref.exposure_ms), "index": int(chunk.reference_index)}
            for i, c in enumerate(CHANNELS):
                values[f"lamp_off_{c}"] = _NAN if lamp_off is None else float(lamp_off.counts[i])
            self._add(reference, ref, values, prefix="reference_")
        if self.calibration is None:
            raise RuntimeError(f"{self.name}: no white reference taken yet; the first chunk must take one")
        primary = self._page(PRIMARY_FIELDS)
        sensor = chunk.sensor if chunk.sensor is not None else self.sensor
        last = None
        for done, entry in enumerate(chunk.entries):
            if self._stopping:
                raise StoppedError(f"{self.name}: stopped after {done} of the chunk's {len(chunk.entries)} "
                                   "entries; its readings are not emitted (measure them again: a resume, or "
                                   "skip= the entries stored)")
            degrees = [float(a) for a in entry["pose_deg"]]
            pose = Pose.from_degrees(degrees)
            reason = rig.check_pose(pose)
            if reason is not None:
                raise RigRejectedError(f"{rig.name} cannot drive to {' '.join(f'{d:g}' for d in degrees)} (degrees) "
                                       f"for plan entry {entry['entry']}: {reason}", reason=reason)
            driver.move_to(pose)
            last = degrees
            chunk.policy.begin_entry(degrees, entry["cell"])
            reading = expose_entry(driver.measure, chunk.policy, chunk.retries)
            rho, sigma = calibrated(reading, self.calibration, cos_theta_i(pose), sensor)
            values = {"entry": int(entry["entry"]), "cell": int(entry["cell"]),
                      "exposure_ms": float(reading.exposure_ms), "flags": int(reading.flags)}
            for i, c in enumerate(CHANNELS):
                values[f"reflectance_{c}"] = _NAN if rho is None else rho[i]
                values[f"sigma_{c}"] = _NAN if sigma is None else sigma[i]
            values.update(zip(AXES, degrees))
            self._add(primary, reading, values)
        return {REFERENCE: reference, PRIMARY: primary}, last

    def _page(self, fields):
        return {"time": [], "data": {self.key(name): [] for name, _, _ in fields},
                "timestamps": {self.key(name): [] for name, _, _ in fields}}

    def _add(self, page, reading, values, prefix=""):
        """Append ``reading``'s raw values and ``values`` (by field, each named ``prefix`` + field) as one
        event of ``page``."""
        moment = float(reading.time if reading.time is not None else time.time())
        values = {**{f"counts_{c}": float(reading.counts[i]) for i, c in enumerate(CHANNELS)},
                  "dark": float(reading.dark), "full_well": float(reading.full_well), "gain": int(reading.gain),
                  "saturated": bool(reading.saturated), **values}
        page["time"].append(moment)
        data, stamps = page["data"], page["timestamps"]
        for name, value in values.items():
            key = self.key(prefix + name)
            data[key].append(value)
            stamps[key].append(moment)
