"""The honest error estimate's parts: noise taken out of held-out residuals, the edge band from a real
rig's reach, block hold-outs, the per-cell error model and its render against the protocol's renderer."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from gonio.acquisition import error_model as em
from gonio.acquisition.holdout import held_out_blocks
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.metrics import render_psnr
from gonio.reconstruction.transforms import to_log


@pytest.fixture(scope="module")
def reach():
    return RigModel.default().reachable_mask() & geometric_valid_mask()


@pytest.fixture(scope="module")
def table():
    return builtin_table("glossy-plastic")


def test_held_out_residuals_lose_the_readings_noise(table):
    rng = np.random.default_rng(0)
    flat = table.reshape(-1, 3)
    cells = rng.choice(np.flatnonzero(geometric_valid_mask()), 4000, replace=False)
    truth = flat[cells]
    eps = em.log_eps(truth)
    sigma = 0.05 * truth + 0.01 * eps
    values = truth + sigma * rng.standard_normal(truth.shape)
    exact = np.stack([to_log(flat[:, c], eps[c]) for c in range(3)]).reshape(3, 90, 90, 180)
    fit = em.residual_variance(exact, eps, cells, values, sigma)
    # a perfect fit: what is left against the noisy readings is their noise
    assert fit["raw"] == pytest.approx(fit["noise"], rel=0.1)
    assert fit["model"] <= 0.2 * fit["raw"]
    # a fit off by 0.1 in the log domain: the model sees the 0.01 the noise does not explain
    off = em.residual_variance(exact + 0.1, eps, cells, values, sigma)
    assert off["model"] == pytest.approx(0.01, rel=0.15)
    # without sigma the noise is all counted as the fit's error
    blind = em.residual_variance(exact + 0.1, eps, cells, values, None)
    assert blind["noise"] == 0 and blind["model"] == pytest.approx(off["raw"])
    assert em.residual_variance(exact, eps, cells[:0], values[:0], None) is None


def test_the_edge_band_is_the_reachable_cells_next_to_the_unreachable_ones(reach):
    band = em.edge_band(reach, 3.0)
    unreachable = geometric_valid_mask() & ~reach
    distance = distance_transform_edt(~unreachable)
    assert band.any() and not (band & ~reach).any()
    assert (distance[band] <= 3.0).all()
    assert not (reach & ~band & (distance <= 3.0)).any()  # every reachable cell that near is in it
    narrow = em.edge_band(reach, 1.0)
    assert narrow.sum() < band.sum() and not (narrow & ~band).any()
    assert 0.05 < band.sum() / reach.sum() < 0.3
    # a rig that reaches every valid cell has no edge
    assert not em.edge_band(geometric_valid_mask()).any()


def test_block_hold_outs_take_whole_blocks():
    cells = np.arange(0, 90 * 90 * 180, 7)
    out = held_out_blocks(cells, 0.4, seed=1)
    assert 0.3 < out.mean() < 0.5
    i, rest = np.divmod(cells, 90 * 180)
    j, k = np.divmod(rest, 180)
    key = (i // 6) * 100_000 + (j // 6) * 100 + k // 12
    for block in np.unique(key)[:200]:
        assert len(set(out[key == block])) == 1
    np.testing.assert_array_equal(out, held_out_blocks(cells[::-1], 0.4, seed=1)[::-1])  # order free


def test_cell_errors_by_region(reach):
    measured = np.flatnonzero(reach.reshape(-1))[:10]
    sd = em.cell_sd(measured, np.full(10, 0.02), reach, 0.01, 0.04, interpolation_gain=1.0,
                    extrapolation_gain=1.0, extrapolation_power=2.0, extrapolation_floor=0.0)
    valid, flat_reach = geometric_valid_mask().reshape(-1), reach.reshape(-1)
    np.testing.assert_allclose(sd[measured], 0.02)
    other = np.flatnonzero(flat_reach)[10:]
    np.testing.assert_allclose(sd[other], 0.1)
    assert (sd[~valid] == 0).all()
    distance = distance_transform_edt(~reach).reshape(-1)
    out = valid & ~flat_reach
    np.testing.assert_allclose(sd[out], 0.2 * distance[out] / 2.0)  # grows with the distance from reach
    floored = em.cell_sd(measured, np.full(10, 0.02), reach, 0.01, 0.0001, extrapolation_floor=0.04,
                         extrapolation_gain=1.0, extrapolation_power=2.0)
    np.testing.assert_allclose(floored[out], sd[out])


def test_the_predicted_psnr_is_the_protocols_render_of_a_perturbed_table(table):
    eps = em.log_eps(table.reshape(-1, 3)[geometric_valid_mask().reshape(-1)])
    valid = geometric_valid_mask().reshape(-1)
    sd = np.where(valid, 0.05, 0.0)
    predicted = em.predicted_render_psnr(table, sd, eps, seed=3)
    rng = np.random.default_rng(7)
    flat = np.maximum(table.reshape(-1, 3), 0)
    perturbed = np.maximum((flat + eps) * np.exp(rng.standard_normal(flat.shape) * sd[:, None]) - eps, 0)
    perturbed[~valid] = table.reshape(-1, 3)[~valid]
    actual = render_psnr(table, perturbed.reshape(table.shape))
    assert predicted == pytest.approx(actual, abs=0.3)
    assert em.predicted_render_psnr(table, sd * 2, eps) < predicted - 5  # twice the error: about 6 dB less
    assert em.predicted_render_psnr(table, np.zeros_like(sd), eps) == float("inf")


def test_distance_to_reach_is_zero_inside_and_grows_outside(reach):
    distance = em.distance_to_reach(reach)
    flat = reach.reshape(-1)
    assert distance.shape == flat.shape and not distance.flags.writeable
    assert np.all(distance[flat] == 0) and np.all(distance[~flat] >= 1)
    np.testing.assert_allclose(distance, distance_transform_edt(~reach).reshape(-1))
    assert em.distance_to_reach(reach) is distance  # cached: a run asks it at every table
