"""The soft devices :func:`~gonio.bluesky.plans.brdf_scan` reads into its events: what no rig device knows.

A Bluesky event holds what the devices read, so the plan's own knowledge of
a reading -- which plan entry and cell it is, the exposure it kept, the
calibrated reflectance and its standard deviation -- is put into soft
signals of a small ophyd-async device that the plan sets (plain Python
setters, no messages: the plan runs in the RunEngine's event loop, where
the signals live) and reads into the same event as the detector::

    point = ScanPoint(name="gonio")           # data keys gonio-entry, gonio-cell, gonio-reflectance_r, ...
    point.put(entry=3, cell=1234, exposure_ms=12.5, flags=0, reflectance=(0.1, 0.2, 0.3), sigma=(1e-3,) * 3)

:class:`ReferencePoint` does the same for the white references' stream
(the exposure and the count of references so far), and :class:`ArmPose`
moves the four axes as one ``Movable``.  This module imports
ophyd-async at its top: import it only once the ``bluesky`` extra is known to
be there (:func:`gonio.bluesky.plans.require_bluesky`).
"""

from __future__ import annotations

import asyncio
import math

from ophyd_async.core import AsyncStatus, StandardReadable, soft_signal_r_and_setter

__all__ = ["CHANNELS", "ArmPose", "ReferencePoint", "ScanPoint"]

#: The colour channels, in gonio's order.
CHANNELS = ("r", "g", "b")


def _number(value):
    """A float for a soft signal: None (no value, e.g. the reflectance of a saturated reading) is NaN."""
    return math.nan if value is None else float(value)


class ScanPoint(StandardReadable):
    """Entry, cell, kept exposure, status flags, reflectance and its sigma of one reading (soft signals)."""

    def __init__(self, name=""):
        self._setters = {}
        with self.add_children_as_readables():
            self.entry = self._signal("entry", int, -1)
            self.cell = self._signal("cell", int, -1)
            self.exposure_ms = self._signal("exposure_ms", float, math.nan, units="ms")
            self.flags = self._signal("flags", int, 0)
            for c in CHANNELS:
                setattr(self, f"reflectance_{c}", self._signal(f"reflectance_{c}", float, math.nan, units="1/sr"))
            for c in CHANNELS:
                setattr(self, f"sigma_{c}", self._signal(f"sigma_{c}", float, math.nan, units="1/sr"))
        super().__init__(name=name)

    def _signal(self, key, datatype, initial, units=None):
        signal, setter = soft_signal_r_and_setter(datatype, initial, units=units)
        self._setters[key] = setter
        return signal

    def put(self, *, entry, cell, exposure_ms, flags, reflectance=None, sigma=None):
        """Set every signal (``reflectance``/``sigma``: three numbers, or None: NaN, e.g. saturated)."""
        s = self._setters
        s["entry"](int(entry))
        s["cell"](int(cell))
        s["exposure_ms"](float(exposure_ms))
        s["flags"](int(flags))
        for i, c in enumerate(CHANNELS):
            s[f"reflectance_{c}"](_number(None if reflectance is None else reflectance[i]))
            s[f"sigma_{c}"](_number(None if sigma is None else sigma[i]))

    def keys(self) -> dict:
        """The data key of each value in an event (what :class:`~gonio.bluesky.callback.GonioCallback` reads)."""
        return {"entry": self.entry.name, "cell": self.cell.name, "exposure_ms": self.exposure_ms.name,
                "flags": self.flags.name,
                "reflectance": [getattr(self, f"reflectance_{c}").name for c in CHANNELS],
                "sigma": [getattr(self, f"sigma_{c}").name for c in CHANNELS]}


class ReferencePoint(StandardReadable):
    """The exposure of a white reference and its number in the scan (soft signals)."""

    def __init__(self, name=""):
        with self.add_children_as_readables():
            self.exposure_ms, self._set_exposure = soft_signal_r_and_setter(float, math.nan, units="ms")
            self.index, self._set_index = soft_signal_r_and_setter(int, -1)
        super().__init__(name=name)

    def put(self, *, exposure_ms, index):
        self._set_exposure(float(exposure_ms))
        self._set_index(int(index))

    def keys(self) -> dict:
        return {"exposure_ms": self.exposure_ms.name, "index": self.index.name}


class ArmPose:
    """The four arm axes as one ``Movable``: ``set((la, le, sa, se))`` (degrees) sets every axis that changes at once.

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

    def __init__(self, axes, name="arm_pose"):
        self._axes = tuple(axes)
        self.name = name
        self.parent = None
        self._last = [None] * len(self._axes)

    @AsyncStatus.wrap
    async def set(self, value):
        targets = [float(v) for v in value]
        if len(targets) != len(self._axes):
            raise ValueError(f"a pose has {len(self._axes)} angles, got {len(targets)}")
        moves = []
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
