"""Sampling: exact counts, valid cells only, spread over blocks, reproducible."""

import numpy as np
import pytest

from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.grid import GRID_SHAPE
from gonio.reconstruction.sampling import parse_block, sample_cells

VALID = geometric_valid_mask()
N_VALID = int(VALID.sum())


@pytest.mark.parametrize("rate", [0.01, 0.025, 0.05, 0.5, 1.0])
def test_exact_count_of_distinct_valid_cells(rate):
    cells = sample_cells(VALID, rate, seed=3)
    assert cells.size == round(rate * N_VALID)
    assert np.unique(cells).size == cells.size
    assert VALID.ravel()[cells].all()
    assert np.all(np.diff(cells) > 0), "cells come back sorted"


def test_same_seed_same_cells_other_seed_other_cells():
    a = sample_cells(VALID, 0.05, seed=0)
    b = sample_cells(VALID, 0.05, seed=0)
    c = sample_cells(VALID, 0.05, seed=1)
    np.testing.assert_array_equal(a, b)
    assert np.intersect1d(a, c).size < 0.2 * a.size


def test_every_block_gets_its_share():
    block = (10, 10, 10)
    cells = sample_cells(VALID, 0.05, seed=0, block=block)
    i, j, k = np.unravel_index(cells, GRID_SHAPE)
    ids = (i // 10) * 162 + (j // 10) * 18 + k // 10
    got = np.bincount(ids, minlength=9 * 9 * 18)
    vi, vj, vk = np.nonzero(VALID)
    per_block = np.bincount((vi // 10) * 162 + (vj // 10) * 18 + vk // 10, minlength=9 * 9 * 18)
    # Largest-remainder rounding: never more than one away from the exact share.
    assert np.all(np.abs(got - 0.05 * per_block) < 1.0)


def test_block_shape_changes_the_draw_not_the_count():
    a = sample_cells(VALID, 0.05, seed=0, block=(10, 10, 10))
    b = sample_cells(VALID, 0.05, seed=0, block=(15, 15, 15))
    assert a.size == b.size
    assert not np.array_equal(a, b)


@pytest.mark.parametrize("rate", [0, -0.1, 1.5])
def test_rate_outside_range_is_refused(rate):
    with pytest.raises(ValueError, match="rate"):
        sample_cells(VALID, rate)


def test_wrong_mask_shape_is_refused():
    with pytest.raises(ValueError, match="shape"):
        sample_cells(np.ones((90, 90, 90), bool), 0.05)


def test_parse_block():
    assert parse_block("10x10x20") == (10, 10, 20)
    for bad in ["10x10", "axbxc", "0x10x10", ""]:
        with pytest.raises(ValueError, match="three positive integers"):
            parse_block(bad)
