"""Noise-aware reconstruction: readings weighed by their uncertainty, exact ones kept, glitches held down."""

import numpy as np
import pytest

from gonio.acquisition.preview_worker import PREVIEW_SETTINGS, solve_in_background, solve_preview
from gonio.reconstruction.fast import FastSettings
from gonio.reconstruction.grid import GRID_SHAPE
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.reconstruct import reconstruct
from gonio.reconstruction.sensor_noise import SensorFigures, sensor_readings
from gonio.reconstruction.trial import run_trial, sample_reference

QUICK = FastSettings(iterations=12)


@pytest.fixture(scope="module")
def plastic():
    return builtin_table("glossy-plastic")


@pytest.fixture(scope="module")
def noisy_readings(plastic):
    """5 % of glossy-plastic read through the default sensor at 10 ms: ``(valid, cells, values, sigma)``."""
    valid, cells, truth = sample_reference(plastic, 0.05, seed=3)
    values, sigma, _ = sensor_readings(truth, cells, SensorFigures.default(), 10.0, np.random.default_rng(3))
    return valid, cells, values, sigma


def test_no_sigma_zero_sigma_and_nan_sigma_give_todays_table_bit_for_bit(plastic):
    valid, cells, values = sample_reference(plastic, 0.02, seed=1)
    today = reconstruct(cells, values, valid=valid, settings=QUICK)
    for sigma in (None, np.zeros_like(values), np.full(values.shape, np.nan)):
        again = reconstruct(cells, values, valid=valid, settings=QUICK, sigma=sigma)
        assert np.array_equal(today, again)
    estimate, eps = solve_preview(cells, values, QUICK)
    estimate_zero, eps_zero = solve_preview(cells, values, QUICK, sigma=np.zeros_like(values))
    assert np.array_equal(estimate, estimate_zero) and np.array_equal(eps, eps_zero)


def test_exact_readings_are_kept_and_noisy_ones_are_denoised(noisy_readings):
    valid, cells, values, sigma = noisy_readings
    sigma = sigma.copy()
    exact = np.arange(cells.size) % 2 == 0
    sigma[exact] = 0.0
    table = reconstruct(cells, values, valid=valid, sigma=sigma, settings=QUICK).reshape(-1, 3)
    np.testing.assert_array_equal(table[cells[exact]], np.maximum(values[exact], 0))
    changed = table[cells[~exact]] != np.maximum(values[~exact], 0)
    assert changed.mean() > 0.9


def test_weighing_the_noise_beats_ignoring_it_on_a_sensor_trial(plastic):
    sensor = SensorFigures.default()
    ignored, _ = run_trial(plastic, 0.05, seed=0, sensor=sensor, exposure=10.0, weigh=False)
    weighed, _ = run_trial(plastic, 0.05, seed=0, sensor=sensor, exposure=10.0, weigh=True)
    assert ignored["weighted"] is False and weighed["weighted"] is True
    assert weighed["render_psnr"] > ignored["render_psnr"] + GAIN_FLOOR_DB, (weighed, ignored)


#: Measured gain of weighing on glossy-plastic, 5 %, 10 ms, seed 0: 4.3 dB (48.07 -> 52.40); a floor under it.
GAIN_FLOOR_DB = 3.0


def test_one_gross_outlier_barely_moves_the_table_away_from_it(noisy_readings):
    valid, cells, values, sigma = noisy_readings
    clean = reconstruct(cells, values, valid=valid, sigma=sigma)
    # A glitch: one reading 30 times too bright, reported with a small sd.
    index = np.argmin(np.abs(cells - np.ravel_multi_index((45, 45, 90), GRID_SHAPE)))
    glitched = values.copy()
    glitched[index] *= 30.0
    spoiled = reconstruct(cells, glitched, valid=valid, sigma=sigma)
    where = np.array(np.unravel_index(cells[index], GRID_SHAPE))
    grid = np.indices(GRID_SHAPE)
    far = (np.abs(grid - where[:, None, None, None]).max(axis=0) > 6) & valid
    change = np.abs(np.log(spoiled[far] + 1e-3) - np.log(clean[far] + 1e-3))
    assert change.max() < FAR_CHANGE_LIMIT, change.max()
    # ... and at the glitched cell the table stays nearer the truth than the glitch.
    at = spoiled.reshape(-1, 3)[cells[index]]
    assert np.all(np.abs(np.log(at / values[index])) < np.abs(np.log(at / glitched[index])))


#: Largest log change far from the glitch: measured 0.007 with the Huber step, 0.38 without it.
FAR_CHANGE_LIMIT = 0.05


def test_bad_sigma_is_refused_with_a_clear_message(noisy_readings):
    valid, cells, values, sigma = noisy_readings
    with pytest.raises(ValueError, match="shape"):
        reconstruct(cells, values, valid=valid, sigma=sigma[:-1])
    with pytest.raises(ValueError, match=">= 0"):
        reconstruct(cells, values, valid=valid, sigma=-sigma)
    with pytest.raises(ValueError, match="fast"):
        reconstruct(cells[:10], values[:10], valid=valid, sigma=sigma[:10], method="paper")


def test_the_worker_process_weighs_as_the_calling_thread_does(noisy_readings):
    _, cells, values, sigma = noisy_readings
    here, eps_here = solve_preview(cells, values, PREVIEW_SETTINGS, sigma=sigma)
    there, eps_there = solve_in_background(cells, values, PREVIEW_SETTINGS, sigma=sigma)
    assert np.array_equal(eps_here, eps_there)
    np.testing.assert_allclose(there, here, atol=1e-5)
    unweighted, _ = solve_preview(cells, values, PREVIEW_SETTINGS)
    assert not np.allclose(unweighted, here, atol=1e-3)


def test_the_data_step_floors_each_spread_so_precise_readings_do_not_starve_the_rest():
    """A reading's share of the data step is its spread's inverse variance relative to the median's, each spread
    with ``sigma_floor`` in quadrature: a reading four times noisier than very precise ones still moves most of
    the way (without the floor a sixteenth), an exact one keeps its full step and no clip, and the penalty
    still follows the readings' own noise."""
    from gonio.reconstruction.fast import _weighted_data

    settings = FastSettings()
    floor = settings.sigma_floor
    assert floor == 0.01
    sigma = np.zeros((3,) + GRID_SHAPE, dtype=np.float32)
    flat = np.array([10, 11, 12, 13])
    sigma.reshape(3, -1)[:, flat] = np.array([0.001, 0.001, 0.004, 0.0], dtype=np.float32)
    share, threshold, level = _weighted_data(sigma, flat, 0.0, settings)
    np.testing.assert_allclose(share[:, 2], (np.hypot(0.001, floor) / np.hypot(0.004, floor)) ** 2, rtol=1e-5)
    np.testing.assert_allclose(threshold[:, 0], settings.huber * np.hypot(0.001, floor), rtol=1e-5)
    assert np.all(share[:, 3] == 1) and np.all(np.isinf(threshold[:, 3]))
    assert level == pytest.approx(0.001, rel=1e-5)
    unfloored, _, _ = _weighted_data(sigma, flat, 0.0, FastSettings(sigma_floor=0.0))
    np.testing.assert_allclose(unfloored[:, 2], 1 / 16, rtol=1e-5)
