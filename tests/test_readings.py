"""combine_readings (gonio/reconstruction/readings.py): repeated readings of a cell merged, by inverse variance."""

import numpy as np
import pytest

from gonio.reconstruction.readings import combine_readings


def test_without_sigma_it_is_the_plain_mean():
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 50, 200)
    values = rng.random((200, 3))
    values[7, 1] = np.nan
    got_cells, got_values, got_sigma = combine_readings(cells, values)
    keep = np.isfinite(values).all(axis=1)
    want_cells = np.unique(cells[keep])
    want_values = np.array([values[keep][cells[keep] == c].mean(axis=0) for c in want_cells])
    assert got_sigma is None
    np.testing.assert_array_equal(got_cells, want_cells)
    np.testing.assert_allclose(got_values, want_values)


def test_inverse_variance_mean_and_sd_per_channel():
    cells = np.array([5, 3, 5])
    values = np.array([[1.0, 2.0, 3.0], [9.0, 9.0, 9.0], [4.0, 2.0, 0.0]])
    sigma = np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [2.0, 1.0, 0.5]])
    cells_out, values_out, sigma_out = combine_readings(cells, values, sigma)
    np.testing.assert_array_equal(cells_out, [3, 5])
    np.testing.assert_allclose(values_out[0], [9.0, 9.0, 9.0])
    np.testing.assert_allclose(sigma_out[0], [0.5, 0.5, 0.5])
    # red: weights 1 and 1/4; green: equal; blue: 1 and 4
    np.testing.assert_allclose(values_out[1], [(1 + 4 / 4) / 1.25, 2.0, (3 + 0 * 4) / 5])
    np.testing.assert_allclose(sigma_out[1], [1 / np.sqrt(1.25), 1 / np.sqrt(2), 1 / np.sqrt(5)])


def test_an_exact_reading_wins_and_nan_sigma_counts_as_exact():
    cells = np.array([1, 1, 1, 2, 2])
    values = np.array([[1.0] * 3, [3.0] * 3, [100.0] * 3, [5.0] * 3, [7.0] * 3])
    sigma = np.array([[0.0] * 3, [np.nan] * 3, [0.1] * 3, [0.2] * 3, [0.2] * 3])
    cells_out, values_out, sigma_out = combine_readings(cells, values, sigma)
    np.testing.assert_array_equal(cells_out, [1, 2])
    np.testing.assert_allclose(values_out[0], [2.0] * 3)      # the two exact ones averaged, the noisy ignored
    assert np.all(sigma_out[0] == 0)
    np.testing.assert_allclose(values_out[1], [6.0] * 3)
    np.testing.assert_allclose(sigma_out[1], [0.2 / np.sqrt(2)] * 3)


def test_rows_with_a_missing_value_are_dropped_and_unique_cells_come_back_sorted():
    cells = np.array([9, 4, 6])
    values = np.array([[1.0] * 3, [np.nan, 1, 1], [2.0] * 3])
    sigma = np.array([[0.1] * 3, [0.1] * 3, [np.nan] * 3])
    cells_out, values_out, sigma_out = combine_readings(cells, values, sigma)
    np.testing.assert_array_equal(cells_out, [6, 9])
    np.testing.assert_allclose(values_out, [[2.0] * 3, [1.0] * 3])
    np.testing.assert_allclose(sigma_out, [[0.0] * 3, [0.1] * 3])


@pytest.mark.parametrize("sigma, words", [
    (np.full((2, 2), 0.1), "shape"),
    (np.array([[0.1, -0.1, 0.1]] * 2), ">= 0"),
    (np.array([[0.1, np.inf, 0.1]] * 2), "finite"),
])
def test_bad_sigma_is_refused(sigma, words):
    with pytest.raises(ValueError, match=words):
        combine_readings([1, 2], np.ones((2, 3)), sigma)
