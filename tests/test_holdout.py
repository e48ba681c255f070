"""The held-out error estimate's parts: the held-out choice, one reading per cell, the score."""

from __future__ import annotations

import numpy as np
import pytest

from gonio.acquisition.holdout import held_out, held_out_error
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.readings import combine_readings
from gonio.reconstruction.transforms import to_log


def test_held_out_cells_do_not_depend_on_order():
    cells = np.arange(200_000)
    mask = held_out(cells, 0.05, seed=3)
    assert 0.045 < mask.mean() < 0.055
    order = np.random.default_rng(0).permutation(cells.size)
    np.testing.assert_array_equal(held_out(cells[order], 0.05, seed=3), mask[order])
    assert not np.array_equal(held_out(cells, 0.05, seed=4), mask)


def test_held_out_choice_of_a_cell_ignores_the_other_cells_and_share_zero_holds_none():
    cells = np.arange(50_000)
    mask = held_out(cells, 0.1, seed=0)
    some = cells[::7]
    np.testing.assert_array_equal(held_out(some, 0.1, seed=0), mask[::7])  # fewer readings so far: same choice
    np.testing.assert_array_equal(held_out(cells, 0.1, seed=0), mask)  # again: the same
    assert not held_out(cells, 0.0).any() and held_out(cells, 0.0).shape == cells.shape
    assert mask[held_out(cells, 0.05, seed=0)].all()  # a smaller share holds out a subset


def test_combined_readings_average_repeats_drop_missing_and_sort():
    cells = [5, 2, 5, 9, 2, 7]
    values = [[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4], [np.nan, 0, 0], [6, 6, 6]]
    unique, mean, _ = combine_readings(cells, values)
    np.testing.assert_array_equal(unique, [2, 5, 7, 9])
    np.testing.assert_array_equal(mean, [[2, 2, 2], [2, 2, 2], [6, 6, 6], [4, 4, 4]])
    # each cell once already: only sorted (stable), values with them
    unique, same, _ = combine_readings([3, 1, 2], [[3, 3, 3], [1, 1, 1], [2, 2, 2]])
    np.testing.assert_array_equal(unique, [1, 2, 3])
    np.testing.assert_array_equal(same[:, 0], [1, 2, 3])


def test_held_out_error_of_a_perfect_and_of_a_worse_estimate():
    rng = np.random.default_rng(1)
    valid = np.flatnonzero(geometric_valid_mask().reshape(-1))
    cells = np.sort(rng.choice(valid, 500, replace=False))
    values = rng.uniform(0.01, 2.0, (cells.size, 3))
    eps = np.full(3, 1e-3)
    estimate = np.zeros((3, valid.max() + 1))
    estimate[:, cells] = to_log(values, eps).T
    log_rmse, psnr = held_out_error(estimate, eps, cells, values)
    assert log_rmse < 1e-12 and psnr > 100
    worse = estimate + np.log(2.0)
    worse_rmse, worse_psnr = held_out_error(worse, eps, cells, values)
    assert worse_rmse == pytest.approx(np.log(2.0)) and worse_psnr < psnr
    assert held_out_error(estimate, eps, cells[:0], values[:0]) == (None, None)
