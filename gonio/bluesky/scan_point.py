"""The small devices :func:`~gonio.bluesky.plans.brdf_scan` uses besides the rig's: what no rig device knows.

A Bluesky event holds what the devices read, so the plan's own knowledge of
a reading -- which plan entry and cell it is, the exposure it kept, the
calibrated reflectance and its standard deviation -- is put into a small
``Readable`` that the plan fills in (plain Python, no messages) and reads
into the same event as the detector::

    point = ScanPoint(name="gonio")           # data keys gonio-entry, gonio-cell, gonio-reflectance_r, ...
    point.put(entry=3, cell=1234, exposure_ms=12.5, flags=0, reflectance=(0.1, 0.2, 0.3), sigma=(1e-3,) * 3)

They are plain Bluesky ``Readable`` s (``read()`` and ``describe()`` return
dicts at once) rather than ophyd-async devices of soft signals: reading one
of those per event cost a sizeable share of the RunEngine path's time
(``gonio bench bluesky``).  :class:`ReferencePoint` does the same for the
white references' stream (the exposure and the count of references so far),
and :class:`ArmPose` moves the four axes (and sets the exposure) as one
``Movable``.  This module imports ophyd-async at its top: import it only
once the ``bluesky`` extra is known to be there
(:func:`gonio.devices.ophyd_config.require_bluesky`).
"""

from __future__ import annotations

import asyncio
import math
import time

from ophyd_async.core import AsyncStatus

__all__ = ["CHANNELS", "ArmPose", "ReferencePoint", "ScanPoint"]

#: The colour channels, in gonio's order.
CHANNELS = ("r", "g", "b")


def _number(value):
    """A float for a reading: None (no value, e.g. the reflectance of a saturated reading) is NaN."""
    return math.nan if value is None else float(value)


class _Values:
    """A Bluesky ``Readable`` of named numbers the plan sets: data keys ``NAME-key``, timestamped when set."""

    #: ``(key, dtype, units)`` of each value, in order.
    FIELDS: tuple = ()

    def __init__(self, name=""):
        self.name = name
        self.parent = None
        self._reading = {f"{name}-{key}": {"value": math.nan if dtype == "number" else -1, "timestamp": time.time()}
                         for key, dtype, _ in self.FIELDS}

    def key(self, field):
        return f"{self.name}-{field}"

    def _set(self, values):
        now = time.time()
        self._reading = {self.key(k): {"value": v, "timestamp": now} for k, v in values.items()}

    def read(self):
        return dict(self._reading)

    def describe(self):
        return {self.key(k): {"source": f"gonio:{self.name}", "dtype": dtype, "shape": [],
                              **({"units": units} if units else {})} for k, dtype, units in self.FIELDS}

    def read_configuration(self):
        return {}

    def describe_configuration(self):
        return {}


class ScanPoint(_Values):
    """Entry, cell, kept exposure, status flags, reflectance and its sigma of one reading."""

    FIELDS = (("entry", "integer", None), ("cell", "integer", None), ("exposure_ms", "number", "ms"),
              ("flags", "integer", None),
              *((f"reflectance_{c}", "number", "1/sr") for c in CHANNELS),
              *((f"sigma_{c}", "number", "1/sr") for c in CHANNELS))

    def put(self, *, entry, cell, exposure_ms, flags, reflectance=None, sigma=None):
        """Set every value (``reflectance``/``sigma``: three numbers, or None: NaN, e.g. saturated)."""
        values = {"entry": int(entry), "cell": int(cell), "exposure_ms": float(exposure_ms), "flags": int(flags)}
        for i, c in enumerate(CHANNELS):
            values[f"reflectance_{c}"] = _number(None if reflectance is None else reflectance[i])
        for i, c in enumerate(CHANNELS):
            values[f"sigma_{c}"] = _number(None if sigma is None else sigma[i])
        self._set(values)

    def keys(self) -> dict:
        """The data key of each value in an event (what :class:`~gonio.bluesky.callback.GonioCallback` reads)."""
        return {"entry": self.key("entry"), "cell": self.key("cell"), "exposure_ms": self.key("exposure_ms"),
                "flags": self.key("flags"), "reflectance": [self.key(f"reflectance_{c}") for c in CHANNELS],
                "sigma": [self.key(f"sigma_{c}") for c in CHANNELS]}

    @property
    def entry(self):
        """The data key of the entry (for a plan's hints)."""
        return _Key(self.key("entry"))


class _Key:
    def __init__(self, name):
        self.name = name


class ReferencePoint(_Values):
    """The exposure of a white reference, its number in the scan and the lamp-off counts checked with it."""

    FIELDS = (("exposure_ms", "number", "ms"), ("index", "integer", None),
              *((f"lamp_off_{c}", "number", "counts") for c in CHANNELS))

    def put(self, *, exposure_ms, index, lamp_off=None):
        """``lamp_off``: the counts (3) of the lamp-off exposure taken with this reference, or None (NaN)."""
        values = {"exposure_ms": float(exposure_ms), "index": int(index)}
        for i, c in enumerate(CHANNELS):
            values[f"lamp_off_{c}"] = _number(None if lamp_off is None else lamp_off[i])
        self._set(values)

    def keys(self) -> dict:
        return {"exposure_ms": self.key("exposure_ms"), "index": self.key("index"),
                "lamp_off": [self.key(f"lamp_off_{c}") for c in CHANNELS]}


class ArmPose:
    """The four arm axes as one ``Movable``: ``set((la, le, sa, se))`` (degrees) sets every axis that changes at once.

    Given the detector's ``exposure`` signal, ``set((la, le, sa, se, exposure_ms))`` sets it too, in the
    same step (one message of the plan for both).

    A rig whose arms move with one command (protocol v1's ``MOVE``) must get
    the four targets together: set one axis at a time and the pose in
    between may be one the rig refuses (the arms too close) or four moves
    instead of one.  ``set`` calls every changing axis's ``set`` in the same
    step of the event loop (before any of them runs), so such a rig can
    gather them into one move, and the status completes when all are done;
    independent motors just move together.  Bluesky tracks it like any
    Movable: ``stop()`` (the RunEngine calls it on a pause or an abort) stops
    every axis that can stop.
    """

    def __init__(self, axes, name="arm_pose", exposure=None):
        self._axes = tuple(axes)
        self._exposure = exposure
        self.name = name
        self.parent = None
        self._last = [None] * len(self._axes)

    @AsyncStatus.wrap
    async def set(self, value):
        targets = [float(v) for v in value]
        exposure = None
        if self._exposure is not None and len(targets) == len(self._axes) + 1:
            exposure = targets.pop()
        if len(targets) != len(self._axes):
            raise ValueError(f"a pose has {len(self._axes)} angles, got {len(targets)}")
        moves = [] if exposure is None else [self._exposure.set(exposure)]
        for i, (axis, target) in enumerate(zip(self._axes, targets)):
            if self._last[i] != target:
                moves.append(axis.set(target))
        self._last = [None] * len(self._axes)  # unknown until every move is done (a failed one may be anywhere)
        if moves:
            await asyncio.gather(*moves)
        self._last = targets

    async def stop(self, success=True):
        self._last = [None] * len(self._axes)
        stops = [axis.stop(success=success) for axis in self._axes if callable(getattr(axis, "stop", None))]
        results = [s for s in stops if s is not None and hasattr(s, "__await__")]
        if results:
            await asyncio.gather(*results, return_exceptions=True)
