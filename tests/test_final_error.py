"""The final table's error map: held-out squares less the noise, each region's signals, and the estimate."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from gonio.acquisition import final_error as fe
from gonio.acquisition.error_model import log_eps
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.transforms import to_log

GAINS = fe.FinalGains()


@pytest.fixture(scope="module")
def reach():
    return RigModel.default().reachable_mask() & geometric_valid_mask()


@pytest.fixture(scope="module")
def run(reach):
    """A table, 20,000 of its reachable cells read exactly (sigma 2 %), and the log domain's eps."""
    table = builtin_table("glossy-plastic")
    rng = np.random.default_rng(0)
    cells = np.sort(rng.choice(np.flatnonzero(reach.reshape(-1)), 20_000, replace=False))
    values = table.reshape(-1, 3)[cells]
    return table, cells, values, 0.02 * values, log_eps(values)


def _uniform(cells, square):
    return cells, np.full((3, cells.size), square)


def _shifted(table, eps, shift):
    """The table moved by ``shift`` in the log domain ``log(rho + eps)``."""
    return (np.maximum(table, 0) + eps) * np.exp(shift) - eps


def test_held_out_squares_take_out_the_readings_noise(run):
    table, cells, values, sigma, eps = run
    exact = np.stack([to_log(table.reshape(-1, 3)[:, c], eps[c]) for c in range(3)]).reshape(3, 90, 90, 180)
    out = np.zeros(cells.size, dtype=bool)
    out[::10] = True
    squares = fe.held_out_squares(exact + 0.1, eps, cells, values, None, {"interpolation": out})
    held, sq = squares["interpolation"]
    np.testing.assert_array_equal(held, cells[out])
    np.testing.assert_allclose(sq, 0.01, rtol=1e-4)  # off by 0.1, readings exact: all of it is the fit's
    noisy = fe.held_out_squares(exact + 0.1, eps, cells, values, 10 * sigma, {"interpolation": out})
    assert noisy["interpolation"][1].max() < 0.01  # a reading's noise explains part of the residual, never below 0
    assert noisy["interpolation"][1].min() >= 0


def test_each_region_gets_its_own_signals(run, reach):
    table, cells, values, sigma, eps = run
    valid = geometric_valid_mask().reshape(-1)
    flat_reach = reach.reshape(-1)
    out = np.flatnonzero(valid & ~flat_reach)
    residuals = {"interpolation": _uniform(cells[::20], 0.01), "extrapolation": _uniform(cells[1::20], 0.04)}
    blended = out[::7]
    details = {"blended": blended, "disagreement": np.full((3, blended.size), 0.3, dtype=np.float32)}
    preview = _shifted(table, eps, 0.2)
    sd, region = fe.final_error_sd(table, preview, cells, values, sigma, reach, residuals, details)
    assert set(region) == {"measured", "in_reach", "out_of_reach"}
    np.testing.assert_array_equal(np.flatnonzero(region["measured"]), cells)
    assert not (region["in_reach"] & region["out_of_reach"]).any() and (sd[~valid] == 0).all()
    inside = np.flatnonzero(region["in_reach"])
    expected = np.hypot(GAINS.reach_change * 0.2, GAINS.reach_map * 0.1)
    np.testing.assert_allclose(np.median(sd[inside], axis=0), expected, rtol=0.02)
    np.testing.assert_allclose(sd[blended], np.hypot(GAINS.disagreement * 0.3, GAINS.blended_change * 0.2), rtol=1e-3)
    # Filled by fast alone, out of reach: the edge map grows with the distance from the reachable region.
    alone = np.setdiff1d(out, blended)
    distance = distance_transform_edt(~reach).reshape(-1)[alone]
    far, near = alone[distance > 10], alone[distance <= 1]
    assert np.median(sd[far, 0]) > 2 * np.median(sd[near, 0])
    np.testing.assert_allclose(np.median(sd[near], axis=0), np.hypot(GAINS.edge_map * 0.2 / np.sqrt(2),
                                                                     GAINS.edge_change * 0.2), rtol=0.05)
    # A measured cell: its reading's sd and the interpolation map combined, never more than the gain times either.
    reading = 0.02 * values / (values + eps)
    assert (sd[cells] <= GAINS.measured * reading + 1e-9).all()
    assert (sd[cells] <= GAINS.measured * GAINS.measured_map * 0.1 + 1e-9).all()


def test_the_estimate_falls_with_each_regions_error_and_says_where_it_lies(run, reach):
    table, cells, values, sigma, eps = run
    residuals = {"interpolation": _uniform(cells[::20], 0.001), "extrapolation": _uniform(cells[1::20], 0.004)}
    figures = fe.final_table_estimate(table, table, cells, values, sigma, reach, residuals)
    assert set(figures["regions"]) == {"measured", "in_reach", "out_of_reach"}
    assert figures["render_psnr"] < min(figures["regions"].values()) + 0.5  # the errors add up
    moved = fe.final_table_estimate(table, _shifted(table, eps, 0.1), cells, values, sigma, reach, residuals)
    assert moved["render_psnr"] < figures["render_psnr"] - 3
    assert moved["regions"]["measured"] == pytest.approx(figures["regions"]["measured"], abs=0.2)
    worse = fe.final_table_estimate(table, table, cells, values, sigma, reach,
                                    {**residuals, "extrapolation": _uniform(cells[1::20], 0.04)})
    assert worse["regions"]["out_of_reach"] < figures["regions"]["out_of_reach"] - 5
    assert worse["regions"]["in_reach"] == pytest.approx(figures["regions"]["in_reach"], abs=0.2)
    assert fe.final_table_estimate(table, table, cells, values, sigma, reach, {}) is None
    empty = {"interpolation": (cells[:0], np.zeros((3, 0)))}
    assert fe.final_table_estimate(table, table, cells, values, sigma, reach, empty) is None
