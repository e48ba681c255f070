"""Reconstructors: exact recovery of sparse signals, the output contract, bad input."""

import numpy as np
import pytest
import scipy.fft

from gonio.reconstruction import metrics
from gonio.reconstruction.fast import FastSettings, reconstruct_fast_log
from gonio.reconstruction.geometry import geometric_valid_mask, valid_mask
from gonio.reconstruction.grid import GRID_SHAPE, TABLE_SHAPE
from gonio.reconstruction.paper import _solve_slab
from gonio.reconstruction.reconstruct import MISSING, reconstruct
from gonio.reconstruction.sampling import sample_cells
from gonio.reconstruction.transforms import inverse_dct_basis

VALID = geometric_valid_mask()


def _sparse_log_table(rng, n_coefficients=40):
    """A log table that is exactly sparse in the global 3-D DCT (low frequencies)."""
    coef = np.zeros((3,) + GRID_SHAPE)
    for c in range(3):
        where = (rng.integers(0, 8, n_coefficients), rng.integers(0, 8, n_coefficients),
                 rng.integers(0, 16, n_coefficients))
        coef[c][where] = rng.normal(0, 30, n_coefficients)
    return scipy.fft.idctn(coef, axes=(1, 2, 3), norm="ortho")


def test_fast_recovers_a_dct_sparse_table_exactly_from_ten_percent():
    rng = np.random.default_rng(0)
    logs = _sparse_log_table(rng)
    measured = rng.random(GRID_SHAPE) < 0.10
    settings = FastSettings(iterations=150, final_penalty=1e-4)
    estimate = reconstruct_fast_log(measured, logs, settings=settings)
    error = np.abs(estimate - logs)[:, ~measured]
    assert error.max() < 1e-4 * np.ptp(logs)


def test_paper_block_solver_recovers_a_block_sparse_signal():
    rng = np.random.default_rng(1)
    shape = (10, 10, 10)
    coef = np.zeros(1000)
    coef[rng.choice(1000, 8, replace=False)] = rng.normal(0, 1, 8)
    block = (inverse_dct_basis(shape) @ coef).reshape(shape)
    measured = np.zeros(shape, bool)
    measured.ravel()[rng.choice(1000, 150, replace=False)] = True
    logs = np.where(measured, block, 0.0)[None]
    out = _solve_slab(measured, logs, np.zeros(1), noise=0.0, block=shape)
    assert np.abs(out[0] - block).max() < 0.05 * np.abs(block).max()


def _synthetic_table():
    """A smooth glossy table on the grid (no data file needed)."""
    from gonio.reconstruction.grid import cell_angles

    theta_h, theta_d, _ = cell_angles()
    lobe = np.exp(-(theta_h / 0.15) ** 2) * (1 + 0.5 * np.cos(theta_d))
    table = np.stack([0.05 + 2 * lobe, 0.03 + 2 * lobe, 0.02 + 1.5 * lobe], axis=-1) * np.ones(TABLE_SHAPE)
    table[~VALID] = MISSING
    return table


def test_output_contract_and_determinism():
    table = _synthetic_table()
    cells = sample_cells(VALID, 0.02, seed=0)
    values = table.reshape(-1, 3)[cells]
    out = reconstruct(cells, values, settings=FastSettings(iterations=10))
    again = reconstruct(cells, values, settings=FastSettings(iterations=10))
    assert out.shape == TABLE_SHAPE and out.dtype == np.float64
    np.testing.assert_array_equal(out, again)
    np.testing.assert_array_equal(out.reshape(-1, 3)[cells], values)  # readings kept exactly
    np.testing.assert_array_equal(out[~VALID], np.broadcast_to(MISSING, out[~VALID].shape))
    assert np.all(out[VALID] >= 0)
    np.testing.assert_array_equal(valid_mask(out), VALID)


def test_declared_noise_denoises_measured_cells_and_helps():
    table = _synthetic_table()
    cells = sample_cells(VALID, 0.05, seed=0)
    rng = np.random.default_rng(0)
    noisy = table.reshape(-1, 3)[cells] * (1 + 0.05 * rng.standard_normal((cells.size, 3)))
    told = reconstruct(cells, noisy, noise=0.05)
    untold = reconstruct(cells, noisy, noise=0.0)
    assert not np.allclose(told.reshape(-1, 3)[cells], noisy)
    assert metrics.render_psnr(table, told) > metrics.render_psnr(table, untold) + 1.0


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c, v: (np.concatenate([c, c[:1]]), np.concatenate([v, v[:1]])), "repeated"),
        (lambda c, v: (c, v[:, :2]), "shape"),
        (lambda c, v: (c, np.where(np.arange(v.size).reshape(v.shape) == 4, np.nan, v)), "NaN"),
        (lambda c, v: (np.concatenate([c, [np.flatnonzero(~VALID.ravel())[0]]]),
                       np.concatenate([v, v[:1]])), "below the horizon"),
        (lambda c, v: (c.astype(float), v), "integer"),
        (lambda c, v: (np.concatenate([c, [10**9]]), np.concatenate([v, v[:1]])), r"\[0, "),
    ],
)
def test_bad_input_is_refused_with_a_message(change, message):
    cells = sample_cells(VALID, 0.001, seed=0)
    values = np.full((cells.size, 3), 0.1)
    cells, values = change(cells, values)
    with pytest.raises(ValueError, match=message):
        reconstruct(cells, values)


def test_unknown_method_and_negative_noise_are_refused():
    cells = sample_cells(VALID, 0.001, seed=0)
    values = np.full((cells.size, 3), 0.1)
    with pytest.raises(ValueError, match="fast, paper"):
        reconstruct(cells, values, method="magic")
    with pytest.raises(ValueError, match="noise"):
        reconstruct(cells, values, noise=-1)


def test_fast_beats_paper_on_a_measured_material(merl_table):
    """The headline claim, on one real table: fast is better by a margin (and this is slow)."""
    reference = merl_table("dark-red-paint")
    valid = valid_mask(reference)
    cells = sample_cells(valid, 0.05, seed=0)
    values = reference.reshape(-1, 3)[cells]
    fast = metrics.evaluate(reference, reconstruct(cells, values, valid=valid))
    paper = metrics.evaluate(reference, reconstruct(cells, values, valid=valid, method="paper"))
    assert fast["render_psnr"] > paper["render_psnr"] + 3
    assert fast["paper_psnr"] > paper["paper_psnr"] + 3
    assert fast["log_rmse"] < paper["log_rmse"]
    # Floors 2 dB under benchmarks/results/paper_table.json (dark-red-paint, 5 %, seed 0, the same draw):
    # fast 67.33 dB Metric 1 and 62.26 dB Metric 2, paper 59.91 and 57.63 dB (deterministic: no noise).
    assert fast["render_psnr"] > 65.3 and fast["paper_psnr"] > 60.2
    assert paper["render_psnr"] > 57.9 and paper["paper_psnr"] > 55.6


def test_fast_log_offset_is_not_dug_out_by_a_few_zeros():
    from gonio.reconstruction.transforms import log_offsets

    rng = np.random.default_rng(3)
    values = 0.3 + 0.02 * rng.standard_normal((20000, 3))
    values[rng.random(20000) < 0.02] = 0.0  # 2 % exact zeros, as in some RGL tables
    plain, robust = log_offsets(values, robust=False), log_offsets(values)
    assert np.allclose(plain, 0.003, rtol=0.05)
    assert np.all(robust > 0.1) and np.all(robust < 0.15)  # half the 5th percentile (~0.27)
    # Both rules scale with the material: a brighter copy gets a proportional eps.
    assert np.allclose(log_offsets(10 * values), 10 * robust)
    # A near-mirror, a fifth of it at zero and a wide dark tail: the percentile is tiny.
    mirror = np.exp(rng.uniform(np.log(1e-6), np.log(1.0), (20000, 3)))
    mirror[rng.random(20000) < 0.2] = 0.0
    assert np.allclose(log_offsets(mirror), log_offsets(mirror, robust=False))


def test_fast_stays_stable_when_half_the_cells_are_measured():
    # The over-relaxed data step diverged at high rates before it was capped
    # by the momentum's stability bound: on this rough table (texture no
    # sparse model holds) some cells ran to 15x the largest reading.
    rng = np.random.default_rng(0)
    table = _synthetic_table() * np.exp(0.3 * rng.standard_normal(TABLE_SHAPE))
    table[~VALID] = MISSING
    cells = sample_cells(VALID, 0.5, seed=0)
    out = reconstruct(cells, table.reshape(-1, 3)[cells], valid=VALID)
    assert np.all(np.isfinite(out))
    assert out[VALID].max() <= 1.01 * table[VALID].max()


def test_noise_around_zero_is_not_clipped_into_a_bias():
    # A cell whose truth is 0 reads as noise of either sign; clipping the negative ones at 0 before the
    # log would average such a region to about 0.4 sd above the truth.
    from gonio.reconstruction.transforms import NEGATIVE_FLOOR, to_log

    eps = np.array([1e-3, 1e-3, 1e-3])
    mapped = to_log(np.array([[-2e-4, 0.0, -5e-3]]), eps)
    np.testing.assert_allclose(mapped, np.log([[8e-4, 1e-3, (1 - NEGATIVE_FLOOR) * 1e-3]]))
    table = _synthetic_table()
    dark = np.zeros(GRID_SHAPE, dtype=bool)
    dark[45:] = True
    table[dark & VALID] = 0.0
    cells = sample_cells(VALID, 0.05, seed=0)
    rng = np.random.default_rng(1)
    sd = 5e-4   # well below each channel's eps (0.016-0.033 here), as a dark cell's read noise is
    values = table.reshape(-1, 3)[cells] + sd * rng.standard_normal((cells.size, 3))
    out = reconstruct(cells, values, sigma=np.full(values.shape, sd))
    far = np.zeros(GRID_SHAPE, dtype=bool)
    far[65:] = True   # away from the bright half's edge, which a smooth fit blurs into the dark one
    bias = out[far & VALID].mean()
    assert abs(bias) < 0.1 * sd, bias / sd   # clipped at 0 before the log, it was 0.37 sd
