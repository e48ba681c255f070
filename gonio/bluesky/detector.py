"""The detector interface a gonio rig shows ophyd-async, shared by the wire rig and the in-process optics.

:class:`BrdfDetector` is an ophyd-async ``StandardReadable`` + ``Triggerable``:
set its ``exposure_ms`` and ``mode`` (``"sample"``: the sensor, ``MEAS``;
``"reference"``: the lamp-monitor white reference, ``REF``), ``trigger()`` it,
and ``read()`` gives the exposure's raw numbers and, for a sample reading
taken after a reference, its calibrated reflectance with the standard
deviation gonio's sensor model gives (``docs/sensor.md``)::

    await detector.mode.set("reference"); await detector.trigger()
    await detector.mode.set("sample");    await detector.trigger()
    values = await detector.read()        # detector-counts_r ... detector-sigma_b

Readings (every one in ``read()``): ``counts_r``, ``counts_g``, ``counts_b``
(hinted; raw counts, dark included), ``dark``, ``full_well``, ``gain``,
``saturated``, ``reflectance_r/g/b`` and ``sigma_r/g/b`` (1/sr; NaN for a
reference, a saturated reading, or before the first reference).  The
reflectance is computed as gonio's engine does
(:func:`gonio.devices.calibration.reflectance` with the last reference
rescaled to the reading's exposure, :func:`gonio.devices.sensor.reflectance_sigma`),
at the pose the axes are at, so a Bluesky plan and ``gonio acquire`` store the
same numbers.  Configuration: ``exposure_ms``, ``mode``.

A subclass says how an exposure is taken (:meth:`BrdfDetector.expose`) and
where the arms are (the ``pose`` callable given to the constructor).
:class:`Lamp` is the rig's lamp as an ophyd-async ``Movable`` (``set(True)``).
"""

from __future__ import annotations

import math
import time
from abc import abstractmethod

from ..devices.ophyd_config import BlueskyMissing

try:
    from bluesky.protocols import Movable, Triggerable
    from ophyd_async.core import AsyncStatus, StandardReadable, soft_signal_r_and_setter, soft_signal_rw
    from ophyd_async.core import StandardReadableFormat as Format
except ImportError as error:  # the optional extra is not installed
    raise BlueskyMissing(error) from error

from ..devices.base import Reading
from ..devices.calibration import Calibration, CalibrationError, reflectance
from ..devices.kinematics import cos_theta_i
from ..devices.sensor import SensorModel, reflectance_sigma

#: The detector's modes: the sensor (``MEAS``) or the lamp-monitor white reference (``REF``).
MODES = ("sample", "reference")
#: Exposure a detector starts with (gonio's default, ms).
DEFAULT_EXPOSURE_MS = 10.0
#: Longest exposure the protocol accepts (ms).
MAX_EXPOSURE_MS = 10000.0
CHANNELS = ("r", "g", "b")
_NAN = float("nan")


def check_exposure(exposure_ms):
    """``exposure_ms`` as a float in (0, 10000] ms, else ValueError naming it."""
    value = float(exposure_ms)
    if not (math.isfinite(value) and 0 < value <= MAX_EXPOSURE_MS):
        raise ValueError(f"exposure {exposure_ms!r} ms is outside (0, {MAX_EXPOSURE_MS:g}] ms")
    return value


class BrdfDetector(StandardReadable, Triggerable):
    """A rig's sensor and white reference as one ophyd-async detector (module docstring).

    Parameters
    ----------
    pose : async callable
        ``await pose()`` -> the :class:`~gonio.devices.base.Pose` the arms are
        at (for ``cos theta_i``), or None when unknown (then no reflectance).
    sensor : SensorModel, optional
        The sensor's noise figures for ``sigma_*`` (default the simulator's).
    name : str
    """

    def __init__(self, pose, sensor: SensorModel | None = None, name: str = ""):
        self._pose = pose
        self.sensor = sensor if sensor is not None else SensorModel.default()
        #: The last lamp reference taken in this session (a Calibration), or None.
        self.calibration: Calibration | None = None
        #: The last exposure as gonio's :class:`~gonio.devices.base.Reading`, or None.
        self.last_reading: Reading | None = None
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.exposure_ms = soft_signal_rw(float, DEFAULT_EXPOSURE_MS, units="ms")
            self.mode = soft_signal_rw(str, "sample")
        setters = {}
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            for c in CHANNELS:
                signal, setters[f"counts_{c}"] = soft_signal_r_and_setter(float, _NAN, units="counts")
                setattr(self, f"counts_{c}", signal)
        with self.add_children_as_readables(Format.CHILD):
            self.dark, setters["dark"] = soft_signal_r_and_setter(float, _NAN, units="counts")
            self.full_well, setters["full_well"] = soft_signal_r_and_setter(float, _NAN, units="counts")
            self.gain, setters["gain"] = soft_signal_r_and_setter(int, 1)
            self.saturated, setters["saturated"] = soft_signal_r_and_setter(bool, False)
            for c in CHANNELS:
                signal, setters[f"reflectance_{c}"] = soft_signal_r_and_setter(float, _NAN, units="1/sr")
                setattr(self, f"reflectance_{c}", signal)
            for c in CHANNELS:
                signal, setters[f"sigma_{c}"] = soft_signal_r_and_setter(float, _NAN, units="1/sr")
                setattr(self, f"sigma_{c}", signal)
        self._setters = setters
        super().__init__(name=name)

    @abstractmethod
    async def expose(self, exposure_ms: float, reference: bool) -> Reading:
        """One exposure of the sensor (``reference`` False) or of the lamp monitor, as a gonio Reading."""

    @AsyncStatus.wrap
    async def trigger(self):
        """Take one exposure in the present ``mode`` at ``exposure_ms``; its numbers are then in ``read()``."""
        mode = await self.mode.get_value()
        if mode not in MODES:
            raise ValueError(f"{self.name}: mode {mode!r} is not one of {', '.join(MODES)}")
        exposure = check_exposure(await self.exposure_ms.get_value())
        reading = await self.expose(exposure, mode == "reference")
        pose = None if mode == "reference" else await self._pose()
        self.publish(reading, reference=mode == "reference", pose=pose)

    def publish(self, reading: Reading, *, reference: bool, pose=None):
        """Put ``reading`` (and, for a sample at a known pose, its reflectance and sigma) in the signals.

        A reference becomes the detector's calibration (unless saturated or
        without signal: then there is none, and the next sample readings have
        no reflectance until a good reference is taken).
        """
        self.last_reading = reading
        rho = sigma = (_NAN, _NAN, _NAN)
        if reference:
            try:
                self.calibration = Calibration(reading)
            except CalibrationError:
                self.calibration = None
        elif self.calibration is not None and pose is not None and not reading.saturated:
            cos = cos_theta_i(pose)
            if cos > 0:
                values = reflectance(reading, self.calibration, cos, rescale=True)
                sigma = tuple(float(x) for x in reflectance_sigma(reading, self.calibration, cos, self.sensor,
                                                                  rho=values))
                rho = tuple(float(x) for x in values)
        set_ = self._setters
        for i, c in enumerate(CHANNELS):
            set_[f"counts_{c}"](float(reading.counts[i]))
            set_[f"reflectance_{c}"](rho[i])
            set_[f"sigma_{c}"](sigma[i])
        set_["dark"](float(reading.dark))
        set_["full_well"](float(reading.full_well))
        set_["gain"](int(reading.gain))
        set_["saturated"](bool(reading.saturated))


class Lamp(StandardReadable, Movable):
    """The rig's lamp: ``set(True)`` lights it, ``set(False)`` puts it out; ``on`` reads the last state set.

    ``switch`` is an async callable ``await switch(on)`` that does it on the rig.
    """

    def __init__(self, switch, initial: bool = False, name: str = ""):
        self._switch = switch
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.on, self._set_on = soft_signal_r_and_setter(bool, bool(initial))
        super().__init__(name=name)

    @AsyncStatus.wrap
    async def set(self, value: bool):
        if not isinstance(value, bool):
            raise ValueError(f"{self.name}: the lamp is set to True (on) or False (off), got {value!r}")
        await self._switch(value)
        self._set_on(value)


def now():
    """Host clock for a Reading's ``time`` (as SerialRig stamps its readings)."""
    return time.time()


__all__ = ["BrdfDetector", "CHANNELS", "DEFAULT_EXPOSURE_MS", "Lamp", "MODES", "check_exposure"]
