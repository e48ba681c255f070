"""Optimal cells for a tiny budget (gonio.reconstruction.optimal), on a small prior trained here."""

from __future__ import annotations

import numpy as np
import pytest

from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.optimal import (
    CRITERIA,
    OptimalDesignError,
    design_condition,
    design_log_det,
    design_mean_variance,
    optimal_cells,
)
from gonio.reconstruction.prior import valid_position

from prior_support import small_prior


@pytest.fixture(scope="module")
def prior():
    return small_prior()


@pytest.fixture(scope="module")
def reach():
    return RigModel.default().reachable_mask()


@pytest.mark.parametrize("criterion", CRITERIA)
def test_cells_are_valid_allowed_unique_and_deterministic(prior, reach, criterion):
    cells = optimal_cells(prior, 12, reach, criterion=criterion, candidates=5000)
    assert cells.shape == (12,) and cells.dtype == np.int64
    assert np.all(valid_position(cells) >= 0)
    assert geometric_valid_mask().ravel()[cells].all()
    assert reach.ravel()[cells].all()
    assert np.unique(cells).size == 12
    again = optimal_cells(prior, 12, reach, criterion=criterion, candidates=5000)
    assert np.array_equal(cells, again)


def test_more_cells_than_components_and_all_valid_cells(prior):
    cells = optimal_cells(prior, 30)  # no mask: every valid cell is a candidate (a draw of 50,000)
    assert np.unique(cells).size == 30 and np.all(valid_position(cells) >= 0)
    assert not np.array_equal(cells, optimal_cells(prior, 30, seed=1))  # another draw of candidates


def _random_draws(reach, count, draws=10):
    pool = np.flatnonzero(reach.ravel())
    rng = np.random.default_rng(5)
    return [rng.choice(pool, count, replace=False) for _ in range(draws)]


def test_d_optimal_design_beats_random_draws(prior, reach):
    cells = optimal_cells(prior, 8, reach, criterion="dopt")
    best = design_log_det(prior, cells, components=4)
    randoms = [design_log_det(prior, r, components=4) for r in _random_draws(reach, 8)]
    assert best > max(randoms), (best, randoms)


def test_i_optimal_design_beats_random_draws(prior, reach):
    cells = optimal_cells(prior, 8, reach)  # the default criterion
    assert np.array_equal(cells, optimal_cells(prior, 8, reach, criterion="iopt"))
    best = design_mean_variance(prior, cells, components=4)
    randoms = [design_mean_variance(prior, r, components=4) for r in _random_draws(reach, 8)]
    assert best < min(randoms), (best, randoms)


def test_condition_design_beats_random_draws(prior, reach):
    cells = optimal_cells(prior, 8, reach, criterion="condition", candidates=5000)
    best = design_condition(prior, cells, components=4)
    randoms = [design_condition(prior, r, components=4) for r in _random_draws(reach, 8)]
    assert best < min(randoms), (best, randoms)
    assert best < 0.5 * np.median(randoms)


def test_bad_requests_name_what_is_accepted(prior, reach):
    few = np.zeros_like(reach)
    few.ravel()[np.flatnonzero(reach.ravel())[:3]] = True
    cases = [
        (dict(count=0), "count 0"),
        (dict(count=4, allowed=few), "1..3"),
        (dict(count=2.5), "count 2.5"),
        (dict(count=4, allowed=few[:10]), "shape"),
        (dict(count=4, allowed=few.astype(int)), "bool"),
        (dict(count=4, criterion="best"), "dopt"),
        (dict(count=4, components=5), "1..4"),
        (dict(count=4, ridge=-1.0), "ridge"),
        (dict(count=4, candidates=0), "candidates"),
        (dict(count=4, seed=-1), "seed"),
    ]
    for kwargs, words in cases:
        with pytest.raises(OptimalDesignError, match=words.replace(".", r"\.")):
            optimal_cells(prior, **kwargs)
    with pytest.raises(OptimalDesignError, match="candidates"):
        optimal_cells(prior, 20, reach, candidates=10)
