"""The held-out error estimate of the online reconstruction: which cells are kept out, and the score there.

No ground truth is needed: a fixed random share of the cells -- chosen by
a hash of the cell index and a seed (:func:`held_out`), so a cell is held
out in every version whatever the order of the readings -- is kept out of
an intermediate reconstruction, and the estimate is scored at those cells
against their readings (:func:`held_out_error`):

* ``log_rmse``: RMS over the held-out cells and the three channels of
  ``log(rho_hat + eps) - log(rho + eps)``, the solver's own log domain
  (``eps`` is 1 % of each channel's median reading).  It includes the
  readings' own noise, so it levels off at the noise floor.
* ``psnr``: a render-like figure, the PSNR of tone-mapped radiance
  ``(rho cos theta_i / e) ** (1 / 2.2)`` at the held-out cells (``e`` the
  99th percentile of the held-out readings' radiance, as the protocol's
  renders expose by the reference), peak 1.

::

    cells, values, _ = combine_readings(arrays["cells"], arrays["reflectance"])   # gonio.reconstruction.readings
    out = held_out(cells, 0.05, seed=0)                  # bool mask over cells
    estimate, eps = solve(cells[~out], values[~out])     # a log estimate (3, *GRID)
    log_rmse, psnr = held_out_error(estimate, eps, cells[out], values[out])
"""

from __future__ import annotations

import functools

import numpy as np

from ..reconstruction.geometry import incoming_cosine
from ..reconstruction.transforms import from_log, to_log

__all__ = ["EXPOSURE_PERCENTILE", "GAMMA", "held_out", "held_out_blocks", "held_out_error"]

#: Display gamma and exposure percentile of the held-out render-like PSNR (as EVALUATION.md).
GAMMA = 2.2
EXPOSURE_PERCENTILE = 99.0


def held_out(cells, share, seed=0):
    """Bool mask over ``cells``: the cells kept out of the intermediate reconstructions.

    A hash (splitmix64) of the cell index and the seed, so the choice of a
    cell never changes while readings accumulate, in any order.
    """
    if share <= 0:
        return np.zeros(np.shape(cells), dtype=bool)
    with np.errstate(over="ignore"):
        z = np.asarray(cells, dtype=np.uint64) + np.uint64((int(seed) * 0x9E3779B97F4A7C15 + 1) % 2**64)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(2**53) < share


#: Edge of the grid blocks (theta_h, theta_d, phi_d steps) that :func:`held_out_blocks` holds out together.
BLOCK = (6, 6, 12)


def held_out_blocks(cells, share, seed=0, block=BLOCK):
    """Bool mask over ``cells``: those in a fixed random ``share`` of grid blocks (whole blocks at a time).

    Cells held out by block have no training neighbour inside their block,
    so the fit must reach them from outside it (an extrapolation when the
    cells lie at the edge of the reachable region).
    """
    cells = np.asarray(cells, dtype=np.int64)
    i, rest = np.divmod(cells, 90 * 180)
    j, k = np.divmod(rest, 180)
    bj, bk = -(-90 // block[1]), -(-180 // block[2])
    blocks = ((i // block[0]) * bj + j // block[1]) * bk + k // block[2]
    return held_out(blocks, share, seed)


@functools.cache
def _cosines():
    """``cos theta_i`` of every grid cell, clamped to [0, 1]; computed once (a grid-sized transform), read-only."""
    cos = np.clip(incoming_cosine(), 0.0, 1.0).reshape(-1)
    cos.setflags(write=False)
    return cos


def held_out_error(estimate, eps, cells, values):
    """Held-out ``(log_rmse, psnr)`` of a log estimate ``(3, *GRID)`` at cells not used in it.

    ``(None, None)`` without cells; ``psnr`` None when the readings' radiance
    is all zero.
    """
    if cells.size == 0:
        return None, None
    predicted_log = estimate.reshape(3, -1)[:, cells].T.astype(np.float64)
    diff = predicted_log - to_log(values, eps)
    log_rmse = float(np.sqrt(np.mean(diff * diff)))
    cos = _cosines()[cells][:, None]
    predicted = from_log(predicted_log, eps)
    radiance, predicted_radiance = np.maximum(values, 0.0) * cos, predicted * cos
    e = float(np.percentile(radiance, EXPOSURE_PERCENTILE))
    psnr = None
    if e > 0:
        t = np.clip(radiance / e, 0, 1) ** (1 / GAMMA)
        t_hat = np.clip(predicted_radiance / e, 0, 1) ** (1 / GAMMA)
        mse = float(np.mean((t - t_hat) ** 2))
        psnr = float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))
    return log_rmse, psnr
