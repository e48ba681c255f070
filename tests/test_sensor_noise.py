"""The sensor model offline (gonio/reconstruction/sensor_noise.py): noise as the rig's, sigma that is honest."""

import numpy as np
import pytest

from gonio.reconstruction.geometry import incoming_cosine
from gonio.reconstruction.sensor_noise import (
    AUTO_TARGET,
    DEFAULT_FULL_WELL,
    DEFAULT_LAMP,
    SensorFigures,
    SensorNoiseError,
    check_exposure,
    sensor_readings,
)

#: A near-normal cell, so cos theta_i is close to 1.
CELL = 0


def _read(truth, exposure, seed=0, **kw):
    cells = np.full(len(truth), CELL)
    return sensor_readings(np.asarray(truth, dtype=float), cells, SensorFigures.default(), exposure,
                           np.random.default_rng(seed), **kw)


def test_readings_scatter_as_their_sigma_says():
    truth = np.tile([[0.02, 0.2, 2.0]], (20000, 1))
    values, sigma, ms = _read(truth, 10.0)
    assert np.all(ms == 10.0)
    cos = incoming_cosine(np.array([CELL]))[0]
    signal = DEFAULT_LAMP * 10 * truth[0] * cos
    reading_part = np.sqrt(signal + 25) / signal           # shot + read noise of the reading, relative
    reference_part = np.sqrt(50000 + 25) / 50000            # of the 10 ms reference
    # One reference for all readings: its error is common, so the scatter is the reading's part only ...
    np.testing.assert_allclose(values.std(axis=0) / truth[0], reading_part, rtol=0.03)
    # ... and sigma holds both.
    np.testing.assert_allclose(sigma.mean(axis=0) / truth[0], np.hypot(reading_part, reference_part), rtol=0.03)


def test_the_reference_noise_is_shared_by_every_reading():
    truth = np.tile([[1.0, 1.0, 1.0]], (4000, 1))
    offsets = [(_read(truth, 10.0, seed=s)[0] - truth).mean() for s in range(20)]
    # Reference sd at 10 ms is about 0.45 %: the trials' mean errors scatter by that much, not by 0.45 % / sqrt(n).
    assert np.std(offsets) > 0.002


def test_ideal_exposure_fills_the_brightest_channel_to_the_target_within_the_cap():
    truth = np.array([[0.01, 0.02, 0.03], [5.0, 1.0, 0.5], [1e-6, 1e-6, 1e-6]])
    values, sigma, ms = _read(truth, "ideal", max_exposure_ms=500.0)
    cos = incoming_cosine(np.array([CELL]))[0]
    brightest = DEFAULT_LAMP * truth.max(axis=1) * cos * ms
    assert brightest[1] == pytest.approx(AUTO_TARGET * (DEFAULT_FULL_WELL - 100), rel=1e-9)
    assert ms[0] == ms[2] == 500.0
    assert sigma[1, 0] / values[1, 0] < 0.01


def test_a_saturating_fixed_exposure_is_taken_again_shorter():
    values, _, ms = _read([[100.0, 1.0, 1.0]], 10.0)       # 5e6 counts at 10 ms
    assert ms[0] == pytest.approx(10.0 / 4 ** 2)
    assert values[0, 0] == pytest.approx(100.0, rel=0.02)


@pytest.mark.parametrize("text", ["0", "-3", "nan", "inf", "1e9", "often"])
def test_bad_exposures_are_refused(text):
    with pytest.raises(SensorNoiseError, match="exposure"):
        check_exposure(text)


def test_exposure_policy_spellings():
    assert check_exposure("IDEAL") == "ideal"
    assert check_exposure("12.5") == 12.5
    with pytest.raises(SensorNoiseError, match="max exposure"):
        check_exposure("ideal", max_exposure_ms=0)
