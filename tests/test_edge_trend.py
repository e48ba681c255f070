"""The readings' local trend past the reach's edge (gonio.reconstruction.edge_trend)."""

from __future__ import annotations

import numpy as np
import pytest

from gonio.devices.rig_model import RigModel
from gonio.reconstruction.edge_trend import EdgeSettings, blend_edge_trend, local_linear_log
from gonio.reconstruction.geometry import distance_to_reach, geometric_valid_mask
from gonio.reconstruction.grid import GRID_SHAPE
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.metrics import render_psnr
from gonio.reconstruction.prior import _valid_flat, train_prior
from gonio.reconstruction.reconstruct import reconstruct
from gonio.reconstruction.trial import sample_reference

SLOPES = np.array([[0.02, -0.01], [-0.03, 0.015], [0.01, 0.04]])  # per channel: per theta_h step, per theta_d step


def _linear_field(flat):
    """A log field linear in theta_h and theta_d (constant along phi_d, which wraps)."""
    i, j, _ = np.unravel_index(flat, GRID_SHAPE)
    return -2.0 + SLOPES[:, :1] * i + SLOPES[:, 1:] * j


def _half_reach():
    """A reach of the cells with theta_d index under 50: its edge a plane, the fit's ideal case."""
    reach = np.zeros(GRID_SHAPE, dtype=bool)
    reach[:, :50, :] = True
    return reach


def test_a_linear_log_field_is_carried_past_the_edge_exactly():
    rng = np.random.default_rng(0)
    reach = _half_reach()
    inside = np.flatnonzero(reach.reshape(-1))
    cells = np.sort(rng.choice(inside, inside.size // 10, replace=False))
    i, j, k = np.meshgrid(np.arange(20, 70), np.arange(50, 56), np.arange(0, 180, 7), indexing="ij")
    targets = np.ravel_multi_index((i.ravel(), j.ravel(), k.ravel()), GRID_SHAPE)
    values, support = local_linear_log(cells, _linear_field(cells), targets, width=3.0)
    np.testing.assert_allclose(values, _linear_field(targets), atol=1e-6)
    # A constant continuation (what a smooth fill does) would be off by the slope times the distance.
    assert np.abs(_linear_field(targets) - _linear_field(targets - 6 * GRID_SHAPE[2])).max() > 0.1
    # The readings' weight falls with the distance past the edge.
    first, last = support[j.ravel() == 50], support[j.ravel() == 55]
    assert first.min() > last.max() > 0


def _inputs(reach, density):
    rng = np.random.default_rng(1)
    valid = _valid_flat()
    inside = valid[reach.reshape(-1)[valid]]
    cells = np.sort(rng.choice(inside, int(density * inside.size), replace=False))
    logs = np.zeros((3,) + GRID_SHAPE)
    logs.reshape(3, -1)[:, cells] = _linear_field(cells)
    eps = np.full(3, 1e-4)
    estimate = np.full((3,) + GRID_SHAPE, -3.0, dtype=np.float32)
    return cells, logs, eps, estimate


def test_the_trend_goes_only_into_the_valid_cells_just_out_of_reach():
    reach = _half_reach()
    cells, logs, eps, estimate = _inputs(reach, 0.05)
    before = estimate.copy()
    settings = EdgeSettings()
    changed = blend_edge_trend(estimate, cells, logs, eps, reach, _valid_flat(), settings)
    distance = distance_to_reach(reach)
    expected = _valid_flat()[(distance[_valid_flat()] > 0) & (distance[_valid_flat()] <= settings.stop)]
    np.testing.assert_array_equal(changed, expected)
    flat, old = estimate.reshape(3, -1), before.reshape(3, -1)
    untouched = np.ones(flat.shape[1], dtype=bool)
    untouched[changed] = False
    np.testing.assert_array_equal(flat[:, untouched], old[:, untouched])
    # share 0.7 of the way from the table's value to the trend (here the field itself, within the clip)
    want = old[:, changed] + settings.share * (np.clip(_linear_field(changed), np.log(1e-4), None) - old[:, changed])
    np.testing.assert_allclose(flat[:, changed], want, atol=1e-4)


def test_a_budget_too_small_to_fix_a_gradient_gets_no_trend():
    reach = _half_reach()
    cells, logs, eps, estimate = _inputs(reach, 0.01)
    before = estimate.copy()
    assert blend_edge_trend(estimate, cells, logs, eps, reach, _valid_flat()).size == 0
    np.testing.assert_array_equal(estimate, before)


def test_a_reach_of_another_shape_is_refused_with_the_shapes():
    cells, logs, eps, estimate = _inputs(_half_reach(), 0.05)
    with pytest.raises(ValueError, match=r"reach has shape \(90, 90\), expected \(90, 90, 180\)"):
        blend_edge_trend(estimate, cells, logs, eps, np.ones((90, 90), dtype=bool), _valid_flat())


def test_with_the_rigs_reach_prior_changes_only_the_cells_out_of_it_and_scores_higher():
    # glossy-plastic rises towards grazing angles (Fresnel): the last readings' trend says so, a smooth fill
    # and a prior that never saw it (trained on the other two built-ins) do not.
    reference = builtin_table("glossy-plastic")
    others = ("rough-metal", "fabric")
    prior = train_prior((builtin_table(n) for n in others), [f"builtin/{n}" for n in others], components=2)
    reach = RigModel.default().reachable_mask()
    valid, cells, values = sample_reference(reference, 0.05, seed=0)
    keep = reach.reshape(-1)[cells]
    cells, values = cells[keep], values[keep]
    details = {}
    plain = reconstruct(cells, values, method="prior", prior=prior, valid=valid)
    trend = reconstruct(cells, values, method="prior", prior=prior, valid=valid, reach=reach, details=details)
    out = geometric_valid_mask() & ~reach
    np.testing.assert_array_equal(trend[~out], plain[~out])
    assert np.all(~reach.reshape(-1)[details["edge_trend"]]) and details["edge_trend"].size > 0
    assert render_psnr(reference, trend) > render_psnr(reference, plain) + 1.0
