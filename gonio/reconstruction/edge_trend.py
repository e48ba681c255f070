"""Past the last readings: the local trend of the log readings, carried a few grid steps out.

A rig that cannot reach grazing angles leaves a blind region, and the cells
just past its edge weigh much in the renders.  ``fast`` continues the table
there smoothly, nearly flat in the log domain, and the prior's fit knows
only what its database does; but a material's reflectance towards grazing
angles rises or falls (a Fresnel rise, sheen), and the trend of the last
readings says more about the next few cells than either.  So where the
reconstruction knows the rig's reach, method ``prior`` mixes into every
valid cell out of reach, up to :attr:`EdgeSettings.stop` grid steps from
it, a local linear fit of the log readings around the cell, weighted by a
Gaussian of :attr:`EdgeSettings.width` steps: first-order normalised
convolution (Knutsson and Westin, "Normalized and differential
convolution", CVPR 1993), which past the readings' edge extrapolates their
gradient.  In reach nothing changes.

    from gonio.reconstruction.edge_trend import blend_edge_trend, local_linear_log

    values, support = local_linear_log(cells, log_values, targets, width=3.0)
    changed = blend_edge_trend(log_estimate, cells, logs, eps, reach, valid_flat)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import distance_to_reach
from .grid import GRID_SHAPE

__all__ = ["EdgeSettings", "blend_edge_trend", "local_linear_log"]

#: The grid's edges: nothing is read beyond theta_h's and theta_d's (a padded copy of the edge readings would
#: stand at the wrong coordinates for a linear fit); phi_d wraps, as in ``fast``'s filters.
_MODES = ("constant", "constant", "wrap")
#: The fit's basis: 1 and the three grid coordinates about the target cell.
_BASIS = ((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1))


@dataclass(frozen=True)
class EdgeSettings:
    """Where and how much of the local trend goes into the table; the defaults are what every benchmark uses.

    Chosen on eight tuning materials of docs/prior.md (beige-fabric, blue-acrylic, brass, cherry-235,
    maroon-plastic, nickel, orange-paint, white-fabric) at 5 % of the reference rig's reachable cells, exact
    readings, each with its fold's prior (docs/prior.md gives the figures).
    """

    #: Standard deviation (grid steps) of the Gaussian that weighs the readings around a cell: 3 gained on
    #: every tuning material, 4 less, 2 lost on seven of the eight (too few readings to fix a gradient).
    width: float = 3.0
    #: Cells out of reach up to this distance (grid steps) from the reachable ones get the trend: 6 and 8
    #: gained about as much, 10 lost most of it with a width of 3 (the fit runs away that far out).
    stop: float = 8.0
    #: Share of the trend in those cells, the rest the table's own value: 0.7, 0.85 and 1 within 0.15 dB on
    #: the mean; 0.7 the safest on the materials that gained least.
    share: float = 0.7
    #: Below this share of the reachable valid cells read, the trend is not fitted: at 5 % it gained on every
    #: tuning material, at 1 % it lost 1.7-4.4 dB on each (too few readings under the Gaussian to fix a
    #: gradient); between the two it is not measured.
    min_density: float = 0.04


def _kernels(width):
    r = int(np.ceil(3 * width))
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / width) ** 2)
    return (g, x * g, x * x * g)


def _moment(grid, orders, kernels, flat_targets):
    """The readings' Gaussian-weighted sums of ``grid * prod (x_j - x0)^order`` at the targets."""
    from scipy import ndimage

    out = grid
    for axis, order in enumerate(orders):
        out = ndimage.correlate1d(out, kernels[order], axis=axis, mode=_MODES[axis])
    return out.reshape(-1)[flat_targets]


def local_linear_log(cells, log_values, targets, width):
    """``((3, n) values, (n,) support)``: the local linear fit of the log readings at each flat target.

    ``cells`` are the readings' flat cells, ``log_values`` their ``(3, m)``
    log values.  ``support`` is the Gaussian-weighted count of readings
    around a target (1 for a reading on it): where it is small the fit is
    poorly determined.
    """
    cells = np.asarray(cells, dtype=np.int64)
    targets = np.asarray(targets, dtype=np.int64)
    kernels = _kernels(width)
    certainty = np.zeros(int(np.prod(GRID_SHAPE)))
    certainty[cells] = 1.0
    certainty = certainty.reshape(GRID_SHAPE)
    n = len(_BASIS)
    gram = np.empty((targets.size, n, n))
    moments = {}
    for i in range(n):
        for j in range(i, n):
            orders = tuple(a + b for a, b in zip(_BASIS[i], _BASIS[j]))
            if orders not in moments:
                moments[orders] = _moment(certainty, orders, kernels, targets)
            gram[:, i, j] = gram[:, j, i] = moments[orders]
    support = gram[:, 0, 0].copy()
    # A ridge of the support's scale keeps a target with readings on one line only solvable.
    gram += (1e-9 * np.maximum(support, 1e-12))[:, None, None] * np.eye(n)
    out = np.empty((log_values.shape[0], targets.size))
    grid = np.zeros(certainty.size)
    for c in range(log_values.shape[0]):
        grid[:] = 0.0
        grid[cells] = log_values[c]
        values = grid.reshape(GRID_SHAPE)
        rhs = np.stack([_moment(values, b, kernels, targets) for b in _BASIS], axis=1)
        out[c] = np.linalg.solve(gram, rhs[..., None])[:, 0, 0]
    return out, support


def blend_edge_trend(estimate, cells, logs, eps, reach, valid_flat, settings=EdgeSettings()):
    """Mix the local trend into ``estimate`` ``(3, *GRID_SHAPE)`` in place; returns the flat cells changed.

    ``logs`` is the readings' log table (``fast``'s), ``reach`` the bool
    ``(*GRID_SHAPE)`` cells the rig can reach, ``valid_flat`` the flat
    valid cells.  The trend is clipped to ``[log eps, the brightest log
    reading + 1]`` per channel, so a steep fit cannot run away.
    """
    cells = np.asarray(cells, dtype=np.int64)
    reach = np.asarray(reach, dtype=bool)
    if reach.size != int(np.prod(GRID_SHAPE)):
        raise ValueError(f"reach has shape {reach.shape}, expected {GRID_SHAPE}")
    reach = reach.reshape(GRID_SHAPE)
    reachable = np.count_nonzero(reach.reshape(-1)[valid_flat])
    if reachable == 0 or cells.size < settings.min_density * reachable:
        return np.zeros(0, dtype=np.int64)
    d = distance_to_reach(reach)[valid_flat]
    targets = valid_flat[(d > 0) & (d <= settings.stop)]
    if targets.size == 0:
        return targets
    log_values = logs.reshape(logs.shape[0], -1)[:, cells]
    trend, _ = local_linear_log(cells, log_values, targets, settings.width)
    low = np.log(np.asarray(eps, dtype=np.float64))[:, None]
    trend = np.clip(trend, low, log_values.max(axis=1, keepdims=True) + 1.0)
    flat = estimate.reshape(estimate.shape[0], -1)
    here = flat[:, targets]
    flat[:, targets] = here + np.float32(settings.share) * (trend - here)
    return targets
