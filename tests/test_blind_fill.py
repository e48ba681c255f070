"""The fill of a blind region: a coarse-grid solve where readings leave valid cells far from every reading."""

import numpy as np
import pytest
import scipy.fft

from gonio.reconstruction import fast
from gonio.reconstruction.blind_band import band_readings
from gonio.reconstruction.fast import FastSettings, coarse_fill, nearest_samples, reconstruct_fast_log
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.grid import GRID_SHAPE

VALID = geometric_valid_mask()


def _smooth_log_table(seed=0):
    """A log table of a few low DCT frequencies: what a converged fill continues well."""
    rng = np.random.default_rng(seed)
    coef = np.zeros((3,) + GRID_SHAPE)
    for c in range(3):
        where = (rng.integers(0, 4, 12), rng.integers(0, 4, 12), rng.integers(0, 6, 12))
        coef[c][where] = rng.normal(0, 40, 12)
    return scipy.fft.idctn(coef, axes=(1, 2, 3), norm="ortho")


def _draw(rate, seed=0, blind_from=None):
    """A random draw of valid cells; with ``blind_from``, none at theta_h rows from there on (a rig's reach)."""
    rng = np.random.default_rng(seed)
    measured = VALID & (rng.random(GRID_SHAPE) < rate)
    if blind_from is not None:
        measured[blind_from:] = False
    return measured


def test_a_dense_draw_makes_no_coarse_solve():
    measured = _draw(0.05)
    distance, _ = nearest_samples(measured)
    assert coarse_fill(measured, _smooth_log_table(), distance) is None


def test_a_blind_region_is_filled_better_from_the_coarse_grid():
    logs = _smooth_log_table()
    measured = _draw(0.05, blind_from=60)
    distance, _ = nearest_samples(measured)
    assert coarse_fill(measured, logs, distance) is not None  # the band test takes the converged fill
    blind = VALID & (distance >= 6)
    assert blind.sum() > 0.1 * VALID.sum()

    def blind_error(settings):
        return np.sqrt(np.mean((reconstruct_fast_log(measured, logs, settings=settings) - logs)[:, blind] ** 2))

    with_fill, without = blind_error(FastSettings()), blind_error(FastSettings(coarse_factor=1))
    assert with_fill < 0.7 * without


def test_the_band_test_keeps_the_short_fill_where_the_converged_one_predicts_the_edge_worse(monkeypatch):
    logs = _smooth_log_table()
    measured = _draw(0.05, blind_from=60)
    distance, _ = nearest_samples(measured)
    far = np.flatnonzero(VALID & (distance >= 6))
    assert fast.fill_band_test(measured, logs, far).converged_better
    # A "converged" fill that is the short one plus a bias far from the readings predicts the edge worse.
    solve = fast._coarse_solve

    def biased(measured, logs, factor, iterations, settings, progress=None):
        fill = solve(measured, logs, factor, iterations, settings, progress)
        return fill + (5.0 if iterations == settings.coarse_iterations else 0.0)

    monkeypatch.setattr(fast, "_coarse_solve", biased)
    assert not fast.fill_band_test(measured, logs, far).converged_better
    assert coarse_fill(measured, logs, distance) is None


def test_without_a_band_to_hold_out_the_coarse_fill_is_used():
    measured = _draw(0.001)  # 0.1 %: the blind region is everywhere, the band would hold every reading
    distance, _ = nearest_samples(measured)
    far = np.flatnonzero(VALID & (distance >= 6))
    assert band_readings(np.flatnonzero(measured), far, 10.0, max_share=0.6) is None
    assert fast.fill_band_test(measured, _smooth_log_table(), far) is None
    assert fast.decide_coarse_fill(measured, _smooth_log_table(), distance) == fast.BlindFill(True, None)


def test_the_band_holds_the_readings_next_to_the_far_cells_only():
    from scipy import ndimage

    measured = _draw(0.05, blind_from=60)
    cells = np.flatnonzero(measured)
    distance, _ = nearest_samples(measured)
    far = np.flatnonzero(VALID & (distance >= 6))
    band = band_readings(cells, far, 10.0, minimum=1, max_share=1.0)
    far_mask = np.zeros(VALID.size, dtype=bool)
    far_mask[far] = True
    to_far = ndimage.distance_transform_edt(~far_mask.reshape(GRID_SHAPE)).reshape(-1)[cells]
    rounding = 2 * np.sqrt(3)  # distances are taken between blocks of 2 x 2 x 2 cells
    outside = np.setdiff1d(np.arange(cells.size), band)
    assert band is not None and np.all(to_far[band] <= 10 + rounding) and np.all(to_far[outside] > 10 - rounding)
    assert band_readings(cells, np.zeros(0, np.int64), 10.0) is None
    assert band_readings(cells, far, 10.0, minimum=cells.size) is None  # too few for a test
    assert band_readings(cells, far, 10.0, max_share=0.01) is None  # too many to hold out


def test_a_coarse_factor_that_does_not_divide_the_grid_is_refused():
    measured = _draw(0.05, blind_from=60)
    with pytest.raises(ValueError, match="coarse factor 4 does not divide the grid"):
        fast._coarse_solve(measured, _smooth_log_table(), 4, 10, FastSettings())


def test_progress_moves_through_the_band_test_and_the_fill_before_the_fine_solve():
    from gonio.reconstruction.solve_progress import SolveProgress

    logs = _smooth_log_table()
    measured = _draw(0.05, blind_from=60)
    settings = FastSettings()
    seen = []
    stages = SolveProgress(lambda f: seen.append((f, dict(stages.done))), settings, weighted=False)
    reconstruct_fast_log(measured, logs, settings=settings, stages=stages)
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert stages.done == stages.units                       # every stage ran (test, fill, fine)
    before_fine = [f for f, done in seen if done["fine"] == 0]
    assert len(before_fine) > 300 and before_fine[-1] > 0.4  # about half the work is before the fine solve
    # with no blind region the test and the fill count as done at once and the solve has the rest
    seen.clear()
    stages = SolveProgress(lambda f: seen.append((f, dict(stages.done))), settings, weighted=False)
    reconstruct_fast_log(_draw(0.05), logs, settings=settings, stages=stages)
    assert [f for f, _ in seen][-1] == 1.0 and len(seen) == settings.iterations + 2


def test_reconstruct_reports_fractions_up_to_one():
    from gonio.reconstruction.reconstruct import reconstruct

    rng = np.random.default_rng(1)
    cells = np.flatnonzero(_draw(0.02, blind_from=60))
    values = np.exp(rng.normal(-2, 0.3, (cells.size, 3)))
    fractions = []
    reconstruct(cells, values, progress=fractions.append)
    assert fractions == sorted(fractions) and 0 < fractions[0] < 0.05 and fractions[-1] == 1.0
