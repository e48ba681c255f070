"""Turning raw readings into reflectance (``docs/protocol.md`` section 6).

A rig's ``MEAS`` gives per channel ``counts_c = dark + gain * exposure *
lamp_c * rho_c * cos(theta_i)`` and its ``REF`` (the lamp-monitor detector,
factory-calibrated to read what a perfect 1/sr reflector at normal incidence
would) ``ref_c = dark + gain * exposure * lamp_c``, so::

    rho_c = (counts_c - dark) / ((ref_c - dark_ref) * cos(theta_i))

:class:`Calibration` holds the lamp reference (and optionally a lamp-off
dark exposure that checks the dark level the rig reports); take one at the
start of a run and again from time to time (that also corrects lamp drift).
:func:`reflectance` applies the formula.

Exposure and gain: the protocol asks for a reference at the *same* exposure
and gain as the reading, and by default a reading at another exposure or gain
is refused.  With ``rescale=True`` the reference's signal is scaled linearly
by ``(gain * exposure) / (gain_ref * exposure_ref)``, which is exact under the
protocol's linear sensor model (and for the simulator) but on real hardware
trusts the sensor's linearity and the gain steps' accuracy; use it to shorten
exposures at specular peaks without taking a reference at each exposure.

The reference's own noise is shared by every reading normalised by it, so
no averaging over readings removes it.  A run that rescales anyway (the
automatic exposure) reads its reference to a share of full well
(``Calibration.take(..., target=0.5)``: once at the given exposure, again
at :func:`reference_exposure`): at 10 ms the simulator's lamp reads 50,000
counts (0.45 % sd), at the 100 ms that reaches half of full well 0.14 %.
On the 16 MERL materials of the error estimate's calibration (none scored
by a target), through ``gonio demo``'s readings at 5 % (``gonio trial
--sensor default --exposure auto``, ``fast``), that raised Metric 1 by 0.21
dB on average and lowered it on none (orange-paint +0.76 dB, yellow-matte-
plastic +0.00); an exact reference did at most 0.1 dB better still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import GonioError
from .base import Reading

#: Largest accepted |dark exposure - reported dark level|, as a fraction of full well.
DARK_TOLERANCE = 0.01
#: With a target, the reference is read again only when that needs this many times its first exposure.
LONGER_FACTOR = 1.5


def reference_exposure(reference: Reading, target, max_exposure_ms=None) -> float | None:
    """The exposure (ms, floored to a microsecond) to read a lamp reference like ``reference`` again at, so
    that its brightest channel reaches ``target`` of full well (at most ``max_exposure_ms``, default 100 x
    its exposure); None where ``reference`` will do: saturated, or that is under :data:`LONGER_FACTOR` x its
    exposure."""
    if reference.saturated:
        return None
    peak = max(max(reference.counts) - reference.dark, 0.0) / reference.exposure_ms
    room = target * (reference.full_well - reference.dark)
    longest = 100.0 * reference.exposure_ms if max_exposure_ms is None else float(max_exposure_ms)
    wanted = room / peak if peak > 0 else longest
    longer = math.floor(min(wanted, longest) * 1000.0) / 1000.0
    return longer if longer >= LONGER_FACTOR * reference.exposure_ms else None


class CalibrationError(GonioError, ValueError):
    """A reading cannot be turned into reflectance (saturated, mismatched, bad geometry...)."""


@dataclass(frozen=True)
class Calibration:
    """A lamp reference (``REF``) and optionally a lamp-off dark exposure, at one exposure and gain."""

    reference: Reading
    dark: Reading | None = None

    def __post_init__(self):
        ref = self.reference
        if ref.saturated:
            raise CalibrationError(
                f"the lamp reference at {ref.exposure_ms:g} ms, gain {ref.gain} is saturated "
                f"(a channel reached full well {ref.full_well:g}): take it with a shorter exposure or lower gain")
        signal = np.asarray(ref.counts, dtype=float) - ref.dark
        if not np.all(signal > 0):
            raise CalibrationError(
                f"the lamp reference has no signal above the dark level {ref.dark:g} "
                f"(counts {tuple(ref.counts)}): is the lamp on and working?")

    @property
    def exposure_ms(self) -> float:
        return self.reference.exposure_ms

    @property
    def gain(self) -> int:
        return self.reference.gain

    @property
    def time(self) -> float:
        """Host clock when the reference was read (to decide when to take a new one)."""
        return self.reference.time

    @property
    def signal(self) -> np.ndarray:
        """``ref_c - dark_ref``: the lamp's signal per channel at this exposure and gain."""
        return np.asarray(self.reference.counts, dtype=float) - self.reference.dark

    @property
    def dark_residual(self) -> np.ndarray | None:
        """Lamp-off counts minus the dark level the rig reported (about 0 on a healthy rig)."""
        if self.dark is None:
            return None
        return np.asarray(self.dark.counts, dtype=float) - self.dark.dark

    @classmethod
    def take(cls, device, exposure_ms, dark=False, dark_tolerance=DARK_TOLERANCE, target=None,
             max_exposure_ms=None):
        """Read the lamp reference (``REF`` with the lamp on) on ``device`` at ``exposure_ms``.

        With ``target`` (a share of full well) the reference is read again at
        :func:`reference_exposure` (capped at ``max_exposure_ms``, default
        ``exposure_ms`` x 100) when that is at least :data:`LONGER_FACTOR`
        times longer, and the longer one is the calibration's: readings are
        then rescaled to it (:func:`reflectance` with ``rescale=True``).
        With ``dark=True`` also a ``MEAS`` with the lamp off at
        ``exposure_ms``, checked against the dark level the rig reports (to
        ``dark_tolerance`` of full well: more means a light leak or a sensor
        fault); the lamp is on again afterwards.  The gain is the device's
        present gain.
        """
        device.set_lamp(True)
        reference = device.reference(exposure_ms)
        longer = None if target is None else reference_exposure(reference, target, max_exposure_ms)
        if longer is not None:
            reference = device.reference(longer)
        dark_reading = None
        if dark:
            device.set_lamp(False)
            try:
                dark_reading = device.measure(exposure_ms)
            finally:
                device.set_lamp(True)
            check_dark(dark_reading, dark_tolerance)
        return cls(reference, dark_reading)


def check_dark(dark_reading: Reading, tolerance=DARK_TOLERANCE):
    """Raise :class:`CalibrationError` unless a lamp-off exposure reads the dark level the rig reports.

    Within ``tolerance`` of full well in every channel; more means a light
    leak or a sensor fault, and every reflectance of the run would be off by
    it.  Every run path takes this check before its first reference
    (:meth:`Calibration.take`, the Bluesky plans).
    """
    residual = np.asarray(dark_reading.counts, dtype=float) - dark_reading.dark
    limit = tolerance * dark_reading.full_well
    if np.any(np.abs(residual) > limit):
        raise CalibrationError(
            f"with the lamp off the sensor read {tuple(dark_reading.counts)} but the rig reports a dark "
            f"level of {dark_reading.dark:g} (off by more than {limit:g} counts): a light leak, or the "
            "sensor's dark pixels are not representative")


def reflectance(reading: Reading, calibration: Calibration, cos_theta_i: float, rescale=False) -> np.ndarray:
    """``rho_c = (counts_c - dark) / ((ref_c - dark_ref) * cos theta_i)`` per channel, an array of 3.

    Refuses (:class:`CalibrationError`) a saturated reading, a reading at
    another exposure or gain than the reference (unless ``rescale=True``,
    see the module docstring) and ``cos_theta_i <= 0`` (the light below the
    sample's horizon: no reflectance is defined).
    """
    if reading.saturated:
        raise CalibrationError(
            f"the reading at {reading.exposure_ms:g} ms, gain {reading.gain} is saturated (a channel "
            f"reached full well {reading.full_well:g}): measure again with a shorter exposure")
    cos_theta_i = float(cos_theta_i)
    if not (math.isfinite(cos_theta_i) and cos_theta_i > 0):
        raise CalibrationError(
            f"cos(theta_i) = {cos_theta_i!r}: the light must be above the sample (cos theta_i > 0)")
    signal = calibration.signal
    same = reading.exposure_ms == calibration.exposure_ms and reading.gain == calibration.gain
    if not same:
        if not rescale:
            raise CalibrationError(
                f"the reading is at {reading.exposure_ms:g} ms, gain {reading.gain} but the reference at "
                f"{calibration.exposure_ms:g} ms, gain {calibration.gain}: take a reference at the same "
                "exposure and gain, or pass rescale=True to scale it linearly")
        signal = signal * ((reading.gain * reading.exposure_ms) / (calibration.gain * calibration.exposure_ms))
    counts = np.asarray(reading.counts, dtype=float)
    return (counts - reading.dark) / (signal * cos_theta_i)
