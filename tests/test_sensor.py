"""The sensor model and each reading's reflectance sigma, against a Monte-Carlo of the simulator's optics.

The simulator (:class:`gonio.sim.optics.Optics`, seeded) draws many readings
of one pose and their lamp references; the standard deviation of the
reflectance they calibrate to must be what :func:`reflectance_sigma` says
for one reading, within a few per cent (the Monte-Carlo's own error is
about 0.5 % at 20,000 draws).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.devices.base import Flag, Pose, Reading
from gonio.devices.calibration import Calibration, CalibrationError, reflectance
from gonio.devices.kinematics import cos_theta_i
from gonio.devices.rig_model import RigModel
from gonio.devices.sensor import SensorError, SensorModel, counts_variance, reflectance_sigma
from gonio.reconstruction import sensor_noise
from gonio.reconstruction.grid import TABLE_SHAPE
from gonio.sim.optics import Optics

POSE = Pose.from_degrees(0.0, 35.0, 180.0, 30.0)
DRAWS = 20_000


def test_the_default_sensor_is_the_simulators():
    sensor = SensorModel.default()
    assert (sensor.read_noise, sensor.electrons_per_count) == (sensor_noise.DEFAULT_READ_NOISE, 1.0)
    assert SensorModel.from_dict({}) == sensor == SensorModel.from_dict(sensor.as_dict())
    assert SensorModel.from_dict({"read_noise": 0}) == SensorModel(0.0, 1.0)


@pytest.mark.parametrize("data, message", [
    ({"read_noise": -1}, r"sensor: key 'read_noise': expected a number of counts \(sd\) within 0..100000, got -1.0"),
    ({"read_noise": "5"}, r"key 'read_noise': expected .* got str '5'"),
    ({"read_noise": True}, r"key 'read_noise': expected .* got bool True"),
    ({"electrons_per_count": 0}, r"key 'electrons_per_count': expected a positive number .* within 1e-06..1e\+06"),
    ({"electrons_per_count": math.nan}, r"key 'electrons_per_count': .* got nan"),
    ({"read_nose": 5}, r"key 'read_nose': unknown key; accepted: read_noise, electrons_per_count"),
    ([5, 1], r"sensor: expected a table with keys read_noise, electrons_per_count, got list"),
])
def test_a_bad_sensor_table_is_refused_naming_the_key(data, message):
    with pytest.raises(SensorError, match=message):
        SensorModel.from_dict(data)


@pytest.fixture(scope="module")
def optics():
    """The simulator's optics on a table of three reflectances: dim, middling and bright, one per channel."""
    table = np.empty(TABLE_SHAPE)
    table[..., 0], table[..., 1], table[..., 2] = 0.0004, 0.03, 1.5
    return lambda seed: Optics(table, RigModel.default(), rng=np.random.default_rng(seed))


DEFAULT_DARK, DEFAULT_READ_NOISE = sensor_noise.DEFAULT_DARK, sensor_noise.DEFAULT_READ_NOISE


def _reading(counts, exposure, gain, flags=None):
    return Reading(tuple(counts), DEFAULT_DARK, sensor_noise.DEFAULT_FULL_WELL, exposure, gain,
                   Flag(0) if flags is None else flags, 0.0)


@pytest.mark.parametrize("exposure, gain, ref_exposure", [(10.0, 1, 10.0), (40.0, 2, 10.0), (2.5, 1, 20.0)])
def test_sigma_is_the_spread_of_the_simulators_readings(optics, exposure, gain, ref_exposure):
    sim = optics(7)
    cos = float(cos_theta_i(POSE))
    rho = np.empty((DRAWS, 3))
    sigmas = np.empty((DRAWS, 3))
    sensor = SensorModel.default()
    for i in range(DRAWS):  # a fresh reference each time: its noise is part of the reflectance's
        ref_counts, _ = sim.read(POSE, ref_exposure, 1, True, 0.0, reference=True)
        counts, saturated = sim.read(POSE, exposure, gain, True, 0.0)
        assert not saturated
        calibration = Calibration(_reading(ref_counts, ref_exposure, 1))
        reading = _reading(counts, exposure, gain)
        rho[i] = reflectance(reading, calibration, cos, rescale=True)
        sigmas[i] = reflectance_sigma(reading, calibration, cos, sensor)
    # sigma of the noise-free reading and reference (what the model says the spread is)
    signal = sim.signal(POSE, exposure, gain, True, 0.0)
    exact = Calibration(_reading(np.array(sim.signal(POSE, ref_exposure, 1, True, 0.0, True)) + DEFAULT_DARK,
                                 ref_exposure, 1))
    predicted = reflectance_sigma(_reading(np.array(signal) + DEFAULT_DARK, exposure, gain), exact, cos, sensor)
    empirical = rho.std(axis=0, ddof=1)
    np.testing.assert_allclose(empirical, predicted, rtol=0.03)
    # and the sigma each noisy reading gets (from its own counts) is right on average too
    np.testing.assert_allclose(sigmas.mean(axis=0), predicted, rtol=0.03)
    np.testing.assert_allclose(rho.mean(axis=0), [0.0004, 0.03, 1.5], rtol=0.02)


def test_a_reading_at_or_below_dark_has_the_read_noise_as_sigma():
    ref = Calibration(_reading([50_100.0, 50_100.0, 50_100.0], 10.0, 1))
    below = _reading([DEFAULT_DARK - 12.0, DEFAULT_DARK, DEFAULT_DARK + 0.0], 10.0, 1)
    sigma = reflectance_sigma(below, ref, 1.0, SensorModel.default())
    rho = reflectance(below, ref, 1.0)
    assert rho[0] < 0 and rho[1] == 0
    assert np.all(np.isfinite(sigma)) and np.all(sigma > 0)
    np.testing.assert_allclose(sigma[1], DEFAULT_READ_NOISE / 50_000.0)
    assert sigma[0] > sigma[1]  # its (negative) reflectance carries the reference's noise too
    np.testing.assert_allclose(reflectance_sigma(below, ref, 1.0, SensorModel(0.0, 1.0))[1:], 0.0, atol=1e-30)


def test_sigma_follows_the_electrons_per_count_and_the_gain():
    ref = Calibration(_reading([50_100.0] * 3, 10.0, 1))
    reading = _reading([10_100.0] * 3, 10.0, 1)
    noiseless_read = SensorModel(0.0, 1.0)
    base = reflectance_sigma(reading, ref, 1.0, noiseless_read)
    # four electrons a count: a quarter of the shot variance in counts, half the sd
    np.testing.assert_allclose(reflectance_sigma(reading, ref, 1.0, SensorModel(0.0, 4.0)), base / 2)
    assert counts_variance([10_100.0], DEFAULT_DARK, 2, noiseless_read)[0] == 20_000.0
    with pytest.raises(CalibrationError, match="saturated"):
        reflectance_sigma(_reading([1e6] * 3, 10.0, 1, Flag.SATURATED), ref, 1.0, noiseless_read)
    with pytest.raises(CalibrationError, match="cos theta_i > 0"):
        reflectance_sigma(reading, ref, 0.0, noiseless_read)
