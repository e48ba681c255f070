"""The honest error estimate: a predicted render PSNR of a whole table against the (unknown) truth.

The held-out cells of the online reconstruction (:mod:`.holdout`) say how
well the table is filled in between readings, but scored naively against
noisy readings they mix the readings' noise into the figure, and they
never see the cells the rig cannot reach.  This module turns them into a
prediction of Metric 1 (render PSNR, EVALUATION.md) of the table:

1. two held-out sets per version: the random share of the measured cells
   (``interpolation``) and a band of measured cells at the edge of the
   reachable region (:func:`edge_band`, ``extrapolation``: the fit must
   reach them from one side, as it reaches the cells nobody can measure);
2. at each set the mean square log residual minus the readings' own noise
   (their ``sigma``, :func:`residual_variance`): the error of the fit
   against the truth, not against the noisy readings;
3. a per-cell error model of the table (:func:`cell_sd`): a measured cell
   errs by its reading's noise, an unmeasured reachable cell by the
   interpolation error, a cell out of reach by the extrapolation error
   (each times a constant calibrated on tuning materials, not the seeds);
4. the table perturbed by that error in the log domain and rendered with
   the protocol's sphere renders (:func:`predicted_render_psnr`): the PSNR
   of the table against its perturbed self predicts its PSNR against the
   truth.

::

    band = edge_band(reach)                                   # bool (90, 90, 180)
    interp = residual_variance(estimate, eps, cells, values, sigma)
    sd = cell_sd(measured_cells, measured_sd, reach, interp["model"], extrap["model"])
    psnr = predicted_render_psnr(table, sd, eps)

Without a reading's sigma (a store from before uncertainties were stored)
its noise counts as zero: the residual then includes the noise, and the
figure is on the pessimistic side.
"""

from __future__ import annotations

import functools

import numpy as np

from ..reconstruction.geometry import distance_to_reach, geometric_valid_mask
from ..reconstruction.metrics import EXPOSURE_PERCENTILE, GAMMA, sphere_geometry
from ..reconstruction.transforms import floored, to_log

__all__ = ["EDGE_WIDTH", "EXTRAPOLATION_GAIN", "INTERPOLATION_GAIN", "cell_sd", "distance_to_reach", "edge_band",
           "log_eps", "log_residuals", "log_sigma", "predicted_render_psnr", "residual_variance", "run_reach",
           "table_psnr_estimate"]

#: Width (grid steps) of the band of reachable cells next to the unreachable ones held out as extrapolation.
EDGE_WIDTH = 3.0
# The gains are calibrated on four tuning materials no target scores (alum-bronze, blue-acrylic,
# beige-fabric, cherry-235: gonio demo at 5 %, auto exposure, readings weighed by their sigma), choosing
# the smallest worst error over them (-1.8, -0.9, +1.4, -2.1 dB); the seeds are scored with them.
#: Error of a measured cell of the table = this times its reading's log sd.
MEASURED_GAIN = 1.0
#: Error of an unmeasured reachable cell of the table = this times the interpolation residual's sd (the
#: final solve, with every iteration and every reading, interpolates far better than the preview scored).
INTERPOLATION_GAIN = 0.1
#: Error of a cell out of reach at :data:`EXTRAPOLATION_DISTANCE` grid steps from the reachable region =
#: this times the extrapolation residual's sd ...
EXTRAPOLATION_GAIN = 0.7
EXTRAPOLATION_DISTANCE = 2.0
#: ... and its mean square grows as the distance to this power.
EXTRAPOLATION_POWER = 1.0
#: The extrapolation's mean square log error at :data:`EXTRAPOLATION_DISTANCE` is taken as at least this:
#: the reachable edge cannot show what a material does at the grazing angles out of reach.
EXTRAPOLATION_FLOOR = 0.03
#: A table whose cells out of reach the learned prior filled (method ``prior``) errs differently there:
#: its ``(interpolation_gain, extrapolation_gain, extrapolation_floor)``, calibrated as above on the same
#: four tuning materials with the default prior (-0.8, -0.3, +1.6, -1.3 dB).
PRIOR_FILLED_GAINS = (0.1, 0.3, 0.1)
#: Monte Carlo draws of the perturbed render.
DRAWS = 2


def log_eps(values):
    """The log domain's offset per channel: 1 % of each channel's median reading (at least 1e-6)."""
    values = np.asarray(values, dtype=float).reshape(-1, 3)
    if values.size == 0:
        return np.full(3, 1e-6)
    return np.maximum(0.01 * np.median(np.maximum(values, 0.0), axis=0), 1e-6)


def log_sigma(values, sigma, eps):
    """The sd of ``log(rho + eps)`` of readings with sd ``sigma`` (first order); 0 where sigma is unknown."""
    values = np.asarray(values, dtype=float).reshape(-1, 3)
    if sigma is None:
        return np.zeros_like(values)
    sigma = np.asarray(sigma, dtype=float).reshape(-1, 3)
    out = sigma / (floored(values, eps) + eps)
    return np.where(np.isfinite(out), out, 0.0)


@functools.lru_cache(maxsize=4)
def _edge_band(reach_bytes, width):
    from scipy.ndimage import distance_transform_edt

    reach = np.frombuffer(reach_bytes, dtype=bool).reshape(geometric_valid_mask().shape)
    unreachable = geometric_valid_mask() & ~reach
    if not unreachable.any():
        band = np.zeros_like(reach)
    else:
        band = reach & (distance_transform_edt(~unreachable) <= width)
    band.setflags(write=False)
    return band


def edge_band(reach, width=EDGE_WIDTH):
    """Bool ``(90, 90, 180)``: reachable cells within ``width`` grid steps of a valid cell out of reach.

    ``reach`` is the rig's reachable mask
    (:meth:`~gonio.devices.rig_model.RigModel.reachable_mask`); cached per mask.
    """
    reach = np.ascontiguousarray(reach, dtype=bool)
    return _edge_band(reach.tobytes(), float(width))


def log_residuals(estimate, eps, cells, values, sigma=None):
    """``(residual, noise)``, both ``(n, 3)``: a log estimate ``(3, *GRID)`` at ``cells`` minus the readings
    ``values`` in the log domain, and the readings' own log sd there (:func:`log_sigma`; 0 without sigma)."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype=float).reshape(-1, 3)
    predicted = estimate.reshape(3, -1)[:, cells].T.astype(np.float64)
    return predicted - to_log(values, eps), log_sigma(values, sigma, eps)


def residual_variance(estimate, eps, cells, values, sigma=None):
    """The held-out log residual of a log estimate ``(3, *GRID)`` at ``cells`` with readings ``values``.

    ``{"cells", "raw", "noise", "model"}``: mean square residual over the
    cells and channels, the readings' own share of it (mean square
    :func:`log_sigma`), and the fit's error against the truth, ``raw -
    noise`` floored at a tenth of ``raw``.  None without cells.
    """
    if np.size(cells) == 0:
        return None
    diff, sd = log_residuals(estimate, eps, cells, values, sigma)
    raw, noise = float(np.mean(diff * diff)), float(np.mean(sd * sd))
    return {"cells": int(np.size(cells)), "raw": raw, "noise": noise, "model": max(raw - noise, 0.1 * raw)}


def cell_sd(measured, measured_sd, reach, interpolation, extrapolation, *, measured_gain=None,
            interpolation_gain=None, extrapolation_gain=None, extrapolation_power=None, extrapolation_floor=None):
    """Per cell (flat, ``N_CELLS``) the predicted sd of the table's log error against the truth.

    ``measured``: the flat cells holding a reading in the table, with
    ``measured_sd`` their readings' log sd ``(n,)`` (times
    :data:`MEASURED_GAIN`); other reachable cells: the sd of
    ``interpolation`` (a mean square) times :data:`INTERPOLATION_GAIN`; a
    valid cell out of reach at ``d`` grid steps from the reachable region:
    the sd of ``extrapolation`` (at least :data:`EXTRAPOLATION_FLOOR`) times :data:`EXTRAPOLATION_GAIN` times
    ``(d / EXTRAPOLATION_DISTANCE) ** (EXTRAPOLATION_POWER / 2)``.  Cells
    outside the valid region: 0 (never rendered).  The keywords override the constants.
    """
    measured_gain = MEASURED_GAIN if measured_gain is None else measured_gain
    interpolation_gain = INTERPOLATION_GAIN if interpolation_gain is None else interpolation_gain
    extrapolation_gain = EXTRAPOLATION_GAIN if extrapolation_gain is None else extrapolation_gain
    power = EXTRAPOLATION_POWER if extrapolation_power is None else extrapolation_power
    floor = EXTRAPOLATION_FLOOR if extrapolation_floor is None else extrapolation_floor
    valid = geometric_valid_mask().reshape(-1)
    distance = distance_to_reach(reach)
    reach = np.asarray(reach, dtype=bool).reshape(-1)
    s_int = interpolation_gain * np.sqrt(max(float(interpolation), 0.0))
    s_ext = extrapolation_gain * np.sqrt(max(float(extrapolation), floor, 0.0))
    sd = np.zeros(valid.size)
    sd[valid & reach] = s_int
    out = valid & ~reach
    sd[out] = s_ext * (distance[out] / EXTRAPOLATION_DISTANCE) ** (power / 2)
    measured = np.asarray(measured, dtype=np.int64).reshape(-1)
    sd[measured] = measured_gain * np.asarray(measured_sd, dtype=float).reshape(-1)
    return sd


def predicted_render_psnr(table, sd, eps, seed=0, draws=DRAWS):
    """Metric 1 of ``table`` against itself perturbed by log errors of sd ``sd`` (per cell, or per cell and channel).

    Each draw multiplies ``rho + eps`` of every cell by ``exp(sd * z)`` (z
    standard normal per cell and channel), renders the three spheres as
    :func:`gonio.reconstruction.metrics.render_psnr` does (nearest-cell
    lookups, the table's own exposure, tone mapping) and takes the mean
    square tone difference; the PSNR of the mean over draws, per image,
    averaged over the images.  ``inf`` when ``sd`` is zero wherever the renders look.
    """
    flat = np.asarray(table, dtype=float).reshape(-1, 3)
    sd = np.asarray(sd, dtype=float)
    sd = sd.reshape(-1, 1) if sd.ndim == 1 else sd.reshape(-1, 3)
    eps = np.asarray(eps, dtype=float).reshape(1, 3)
    geom = sphere_geometry()
    n_sphere = int(geom.mask.sum())
    rng = np.random.default_rng(seed)
    values = []
    for cells, cosines in zip(geom.cells, geom.cosines):
        unique, inverse = np.unique(cells, return_inverse=True)
        rho = np.maximum(flat[unique], 0.0)
        radiance = rho[inverse] * cosines[:, None]
        pooled = np.concatenate([radiance.reshape(-1), np.zeros(3 * (n_sphere - cells.size))])
        e = float(np.percentile(pooled, EXPOSURE_PERCENTILE))
        if e <= 0:
            values.append(float("inf"))
            continue
        t = np.clip(radiance / e, 0, 1) ** (1 / GAMMA)
        mse = 0.0
        for _ in range(draws):
            z = rng.standard_normal(rho.shape) * sd[unique]
            perturbed = np.where(z == 0, rho, np.maximum((rho + eps) * np.exp(z) - eps, 0.0))
            t_hat = np.clip(perturbed[inverse] * cosines[:, None] / e, 0, 1) ** (1 / GAMMA)
            mse += float(np.sum((t - t_hat) ** 2)) / (3 * n_sphere) / draws
        values.append(float("inf") if mse == 0 else 10 * np.log10(1.0 / mse))
    return float(np.mean(values))


def run_reach(store, run_id):
    """The valid cells the run's rig reaches (its plan's rig; the default rig if the plan names none)."""
    from ..devices.rig_model import RigModel

    rig = None
    run = store.get_run(run_id)
    if run is not None and run.get("plan_id") is not None:
        rig = store.get_plan(run["plan_id"]).get("rig")
    default = RigModel.default()
    model = RigModel.from_dict(rig) if rig else default
    if model == default:
        model = default  # its reach is computed once per process (about a second)
    return model.reachable_mask() & geometric_valid_mask()


def table_psnr_estimate(table, cells, values, sigma, reach, record, method="fast"):
    """The predicted render PSNR of ``table`` whose ``cells`` hold readings ``values`` (sd ``sigma`` or
    None), from a version's held-out residuals ``record["interpolation"]`` and ``["extrapolation"]``
    (:func:`residual_variance`; the interpolation stands in for a missing extrapolation).  None without them.
    ``method``: how the table was made (``prior``: with :data:`PRIOR_FILLED_GAINS`).
    """
    interpolation, extrapolation = record.get("interpolation"), record.get("extrapolation")
    if interpolation is None:
        return None
    eps = log_eps(values)
    measured_sd = np.sqrt(np.mean(log_sigma(values, sigma, eps) ** 2, axis=1))
    gains = {}
    if method == "prior":
        gains = dict(zip(("interpolation_gain", "extrapolation_gain", "extrapolation_floor"), PRIOR_FILLED_GAINS))
    sd = cell_sd(cells, measured_sd, reach, interpolation["model"], (extrapolation or interpolation)["model"],
                 **gains)
    return predicted_render_psnr(table, sd, eps)
