"""The rig's reading noise reproduced offline from the sensor model, for ``gonio trial``.

A trial normally reads its reference table exactly (or with a flat relative
noise).  :func:`sensor_readings` instead takes each sampled reflectance
through the sensor of ``docs/protocol.md`` section 6, as the rig and the
simulator do: a lamp reference, a reading at some exposure, shot and read
noise on both, dark subtraction, the normalisation, and a standard
deviation per channel as the run would report it::

    from gonio.reconstruction.sensor_noise import SensorFigures, sensor_readings
    values, sigma, exposure = sensor_readings(truth, cells, SensorFigures.default(), "ideal", rng)

The exposure policy is a fixed number of milliseconds (every reading at the
same exposure, as a run without exposure control takes them) or
``"ideal"``: the exposure that puts the brightest channel of the **true**
signal at :data:`AUTO_TARGET` of full well, capped at ``max_exposure_ms``,
with no time budget.  A run's own policy (``auto``) knows only the readings
before and spends a budget, so it does worse; it needs a plan's order and
lives above this layer (:mod:`gonio.acquisition.offline_run`, ``gonio trial
--exposure auto``).  A reading that would saturate is taken again at a
quarter of the exposure, as the run loop does.

This module holds the sensor's documented default figures (the
simulator's: :data:`DEFAULT_LAMP` counts per ms, :data:`DEFAULT_DARK`,
:data:`DEFAULT_FULL_WELL`, :data:`DEFAULT_READ_NOISE` counts sd, one
electron per count at gain 1).  Reconstruction sits below the device
layer, so :class:`SensorFigures` is a small stand-in; any object with
``read_noise`` and ``electrons_per_count`` (such as the device layer's
``SensorModel``) may be passed instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GonioError
from .geometry import incoming_cosine

__all__ = ["SensorFigures", "SensorNoiseError", "sensor_readings", "reading_sigma", "signal_variance", "check_exposure",
           "DEFAULT_LAMP", "DEFAULT_DARK", "DEFAULT_FULL_WELL", "DEFAULT_READ_NOISE",
           "DEFAULT_ELECTRONS_PER_COUNT", "AUTO_TARGET", "DEFAULT_MAX_EXPOSURE_MS",
           "DEFAULT_REFERENCE_EXPOSURE_MS", "IDEAL", "MAX_EXPOSURE_MS"]

#: Lamp signal, counts per ms at gain 1, every channel (what ``REF`` reads above dark).
DEFAULT_LAMP = 5000.0
#: Dark level, counts (subtracted exactly; the noise is on top).
DEFAULT_DARK = 100.0
#: Full well, counts: the clipping level.
DEFAULT_FULL_WELL = 1_000_000.0
#: Read noise, counts (standard deviation).
DEFAULT_READ_NOISE = 5.0
#: Electrons per count at gain 1 (shot variance in counts = gain * signal / this).
DEFAULT_ELECTRONS_PER_COUNT = 1.0
#: The exposure policy of :func:`sensor_readings` that reads every cell at its ideal exposure.
IDEAL = "ideal"
#: Share of full well the ``ideal`` policy aims the brightest channel at.
AUTO_TARGET = 0.5
#: Default cap of the ``ideal`` policy's exposure, ms.
DEFAULT_MAX_EXPOSURE_MS = 1000.0
#: Exposure of the lamp reference a run takes, ms.
DEFAULT_REFERENCE_EXPOSURE_MS = 10.0
#: Largest exposure accepted, ms (a minute).
MAX_EXPOSURE_MS = 60_000.0
#: How many times a saturated reading is taken again at a quarter of the exposure.
SATURATION_RETRIES = 8


class SensorNoiseError(GonioError, ValueError):
    """An exposure policy or sensor figure that cannot be used."""


@dataclass(frozen=True)
class SensorFigures:
    """The sensor figures the noise depends on; :meth:`default` is the simulator's sensor."""

    read_noise: float = DEFAULT_READ_NOISE
    electrons_per_count: float = DEFAULT_ELECTRONS_PER_COUNT
    lamp: float = DEFAULT_LAMP
    dark: float = DEFAULT_DARK
    full_well: float = DEFAULT_FULL_WELL

    @classmethod
    def default(cls) -> SensorFigures:
        return cls()


def check_exposure(exposure, max_exposure_ms=DEFAULT_MAX_EXPOSURE_MS):
    """``"ideal"`` or a float of ms in (0, :data:`MAX_EXPOSURE_MS`]; :class:`SensorNoiseError` otherwise."""
    if not (np.isfinite(max_exposure_ms) and 0 < max_exposure_ms <= MAX_EXPOSURE_MS):
        raise SensorNoiseError(f"max exposure {max_exposure_ms!r} ms is outside (0, {MAX_EXPOSURE_MS:g}]")
    if isinstance(exposure, str):
        if exposure.strip().lower() == IDEAL:
            return IDEAL
        try:
            exposure = float(exposure)
        except ValueError:
            raise SensorNoiseError(f"exposure {exposure!r} is neither 'ideal' nor a number of ms") from None
    value = float(exposure)
    if not (np.isfinite(value) and 0 < value <= MAX_EXPOSURE_MS):
        raise SensorNoiseError(f"exposure {exposure!r} ms is outside (0, {MAX_EXPOSURE_MS:g}]; "
                               "give a number of ms or 'ideal'")
    return value


def signal_variance(signal, gain, sensor):
    """Variance (counts^2) of a reading whose signal above dark is ``signal`` counts (shot term clamped at 0)."""
    return gain * np.maximum(signal, 0.0) / float(sensor.electrons_per_count) + float(sensor.read_noise) ** 2


def reading_sigma(rho, signal, reference_signal, scale, cos_theta_i, sensor, gain=1.0, reference_gain=None):
    """Standard deviation of ``rho = signal / (reference_signal * scale * cos)``, from the measured counts.

    ``signal`` and ``reference_signal`` are dark-subtracted counts of the
    reading (at ``gain``) and of the lamp reference (at ``reference_gain``,
    default ``gain``), ``scale`` the reading's gain x exposure over the
    reference's; the shot variance is taken at the measured counts (clamped
    at 0), as a rig can.  First order: the relative variances add.
    """
    denominator = reference_signal * scale * cos_theta_i
    var_signal = signal_variance(signal, gain, sensor)
    var_reference = signal_variance(reference_signal, gain if reference_gain is None else reference_gain, sensor)
    return np.sqrt(var_signal / denominator ** 2 + (rho * rho) * var_reference / reference_signal ** 2)


def sensor_readings(truth, cells, sensor, exposure, rng, *, max_exposure_ms=DEFAULT_MAX_EXPOSURE_MS,
                    reference_exposure_ms=DEFAULT_REFERENCE_EXPOSURE_MS, gain=1.0):
    """Noisy reflectance readings of ``cells`` of ``truth``, their sigma and exposures.

    Parameters
    ----------
    truth : float array ``(m, 3)``
        The true reflectance of the cells.
    cells : int array ``(m,)``
        Their flat grid indices (for ``cos theta_i``).
    sensor : SensorFigures or an object with ``read_noise`` and ``electrons_per_count``
        (the lamp, dark and full well then take the defaults).
    exposure : ``"ideal"`` or float ms
    rng : numpy.random.Generator
    max_exposure_ms, reference_exposure_ms : float
    gain : float

    Returns
    -------
    values : float array ``(m, 3)``  the reflectance the rig would compute
    sigma : float array ``(m, 3)``   its standard deviation, as the run reports it
    exposure_ms : float array ``(m,)``
    """
    exposure = check_exposure(exposure, max_exposure_ms)
    truth = np.maximum(np.asarray(truth, dtype=float).reshape(-1, 3), 0.0)
    cells = np.asarray(cells).reshape(-1)
    lamp = float(getattr(sensor, "lamp", DEFAULT_LAMP))
    full_well = float(getattr(sensor, "full_well", DEFAULT_FULL_WELL))
    dark = float(getattr(sensor, "dark", DEFAULT_DARK))
    cos = np.clip(incoming_cosine(cells), 1e-6, 1.0)
    # One lamp reference for the whole trial (a run's first calibration):
    # its noise is common to every reading.
    ref_true = gain * reference_exposure_ms * lamp
    ref_signal = ref_true + np.sqrt(signal_variance(ref_true, gain, sensor)) * rng.standard_normal(3)
    rate = gain * lamp * truth * cos[:, None]                       # counts per ms above dark
    if exposure == IDEAL:
        brightest = np.maximum(rate.max(axis=1), 1e-300)
        ms = np.minimum(AUTO_TARGET * (full_well - dark) / brightest, max_exposure_ms)
    else:
        ms = np.full(cells.size, exposure)
    noise = rng.standard_normal(truth.shape)
    for _ in range(SATURATION_RETRIES):
        counts = dark + rate * ms[:, None] + np.sqrt(signal_variance(rate * ms[:, None], gain, sensor)) * noise
        saturated = (counts >= full_well).any(axis=1)
        if not saturated.any():
            break
        ms = np.where(saturated, ms / 4.0, ms)
    counts = np.clip(counts, 0.0, full_well)
    signal = counts - dark
    scale = ms[:, None] / reference_exposure_ms
    values = signal / (ref_signal[None, :] * scale * cos[:, None])
    sigma = reading_sigma(values, signal, ref_signal[None, :], scale, cos[:, None], sensor, gain)
    return values, sigma, ms
