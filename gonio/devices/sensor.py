"""The sensor's noise model, and the standard deviation it gives each calibrated reflectance.

A reading's raw counts per channel (``docs/protocol.md`` section 6,
``docs/sensor.md``) have, around their mean, the variance::

    var(counts) = gain * max(counts - dark, 0) / electrons_per_count + read_noise**2

(shot noise: ``electrons_per_count`` electrons make one count at gain 1, so
at gain ``g`` one count is ``electrons_per_count / g`` electrons; read noise:
``read_noise`` counts sd, whatever the signal).  The dark level the rig
reports is the mean of its dark pixels and is taken as exact.  The lamp
reference (``REF``) has the same model.  Through ``rho = (counts - dark) /
((ref - dark_ref) * scale * cos theta_i)`` (``scale`` the exposure and gain
rescale of the reference, 1 when they match) the relative variances add, to
first order::

    sigma_rho**2 = var(counts) / (S_ref * scale * cos)**2 + rho**2 * var(ref) / S_ref**2

with ``S_ref = ref - dark_ref``.  A reading at or below dark has no shot
term but keeps its read noise, so its sigma is finite and positive.

Use::

    from gonio.devices.sensor import SensorModel, reflectance_sigma

    sensor = SensorModel.default()                  # the simulator's documented sensor
    sensor = SensorModel.from_dict({"read_noise": 3.2, "electrons_per_count": 0.8})
    sigma = reflectance_sigma(reading, calibration, cos_theta_i, sensor)   # array of 3

A rig's owner gives their sensor's figures in the rig file's ``[sensor]``
table (:mod:`gonio.devices.rig_file`); :attr:`RigModel.sensor
<gonio.devices.rig_model.RigModel.sensor>` carries them into the plan (its
rig) and the run engine, which hands them to the run loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import GonioError

# the documented sensor's figures have one home, below the devices (offline trials use them too)
from ..reconstruction.sensor_noise import (
    DEFAULT_ELECTRONS_PER_COUNT,
    DEFAULT_READ_NOISE,
    reading_sigma,
    signal_variance,
)
from .calibration import reflectance

__all__ = ["ELECTRONS_PER_COUNT_RANGE", "READ_NOISE_RANGE", "SENSOR_KEYS", "calibrated",
           "SensorError", "SensorModel", "counts_variance", "reflectance_sigma"]

#: The keys of a rig file's ``[sensor]`` table.
SENSOR_KEYS = ("read_noise", "electrons_per_count")
#: Accepted ``read_noise`` (counts sd), ends included.
READ_NOISE_RANGE = (0.0, 100_000.0)
#: Accepted ``electrons_per_count`` (at gain 1), ends included.
ELECTRONS_PER_COUNT_RANGE = (1e-6, 1e6)


class SensorError(GonioError, ValueError):
    """A ``[sensor]`` table that is not a sensor; ``key`` names the key (None: the table itself)."""

    def __init__(self, key, message):
        self.key = key
        self.detail = message
        super().__init__(f"sensor: key '{key}': {message}" if key else f"sensor: {message}")


def _bounded(data, key, bounds, default, what):
    if key not in data:
        return default
    value = data[key]
    accepted = f"{what} within {bounds[0]:g}..{bounds[1]:g}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SensorError(key, f"expected {accepted}, got {type(value).__name__} {value!r}"[:200])
    value = float(value)
    if not (math.isfinite(value) and bounds[0] <= value <= bounds[1]):
        raise SensorError(key, f"expected {accepted}, got {value!r}")
    return value


@dataclass(frozen=True)
class SensorModel:
    """A sensor's noise figures: ``read_noise`` (counts sd) and ``electrons_per_count`` at gain 1."""

    read_noise: float = DEFAULT_READ_NOISE
    electrons_per_count: float = DEFAULT_ELECTRONS_PER_COUNT

    @classmethod
    def default(cls) -> SensorModel:
        """The simulator's documented sensor: read noise 5 counts, 1 electron per count at gain 1."""
        return cls(DEFAULT_READ_NOISE, DEFAULT_ELECTRONS_PER_COUNT)

    @classmethod
    def from_dict(cls, data) -> SensorModel:
        """A sensor from a rig file's ``[sensor]`` table; a key left out keeps the default's figure.

        Raises :class:`SensorError` naming the key for an unknown key, a
        value that is not a number, or one outside :data:`READ_NOISE_RANGE`
        / :data:`ELECTRONS_PER_COUNT_RANGE`.
        """
        if not isinstance(data, dict):
            raise SensorError(None, f"expected a table with keys {', '.join(SENSOR_KEYS)}, "
                                    f"got {type(data).__name__} {data!r}"[:200])
        for key in data:
            if key not in SENSOR_KEYS:
                raise SensorError(key, f"unknown key; accepted: {', '.join(SENSOR_KEYS)}")
        return cls(_bounded(data, "read_noise", READ_NOISE_RANGE, DEFAULT_READ_NOISE, "a number of counts (sd)"),
                   _bounded(data, "electrons_per_count", ELECTRONS_PER_COUNT_RANGE, DEFAULT_ELECTRONS_PER_COUNT,
                            "a positive number of electrons per count at gain 1"))

    def as_dict(self) -> dict:
        """The ``[sensor]`` table of this sensor (``from_dict(as_dict())`` gives it back)."""
        return {"read_noise": self.read_noise, "electrons_per_count": self.electrons_per_count}


def counts_variance(counts, dark, gain, sensor: SensorModel) -> np.ndarray:
    """Variance (counts squared) of raw ``counts`` (array-like) above a reported ``dark``, at ``gain``."""
    return signal_variance(np.asarray(counts, dtype=float) - float(dark), gain, sensor)


def reflectance_sigma(reading, calibration, cos_theta_i, sensor: SensorModel, rescale=True, rho=None) -> np.ndarray:
    """Standard deviation (3,) of :func:`~gonio.devices.calibration.reflectance` of ``reading``, per channel.

    Shot and read noise of the reading and of ``calibration``'s lamp
    reference, propagated through the dark subtraction and the
    normalisation (first order; see the module docstring).  Raises
    :class:`~gonio.devices.calibration.CalibrationError` where
    ``reflectance`` does (saturated, mismatched exposure without
    ``rescale``, ``cos_theta_i <= 0``).  ``rho``: that reflectance when the
    caller has just computed it (then not computed, nor checked, again).
    """
    if rho is None:  # the caller may pass the reflectance it has just computed (it checked the arguments)
        rho = reflectance(reading, calibration, cos_theta_i, rescale=rescale)
    rho = np.asarray(rho, dtype=float)
    ref = calibration.reference
    scale = (reading.gain * reading.exposure_ms) / (ref.gain * ref.exposure_ms)
    signal = np.asarray(reading.counts, dtype=float) - reading.dark
    return reading_sigma(rho, signal, calibration.signal, scale, float(cos_theta_i), sensor, reading.gain,
                         reference_gain=ref.gain)


def calibrated(reading, calibration, cos_theta_i, sensor: SensorModel):
    """``(reflectance, sigma)`` of a sample reading as stored: two lists of 3 floats, or ``(None, None)``
    for a saturated reading (its counts say nothing about the reflectance beyond a lower bound).

    What every run path stores beside the raw counts (gonio's run loop, the
    Bluesky plans and flyer); the reflectance is rescaled to the reference's
    exposure and gain (:func:`~gonio.devices.calibration.reflectance`).
    """
    if reading.saturated:
        return None, None
    rho = reflectance(reading, calibration, cos_theta_i, rescale=True)
    sigma = reflectance_sigma(reading, calibration, cos_theta_i, sensor, rho=rho)
    return [float(x) for x in rho], [float(x) for x in sigma]
