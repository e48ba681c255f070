"""The final table's error estimate: a per-cell, per-channel error map from what the run itself shows.

The previews' estimate (:func:`.error_model.table_psnr_estimate`) spreads one
mean residual over a whole region.  The final table has more to go on, and
its figure is the one a lab reports, so its error map is built per cell and
channel from four things the run has without the truth:

- the **held-out residual maps**: the last preview's squared log residual
  at its held-out cells, less each reading's own variance, spread over the
  grid by normalised convolution (:func:`~gonio.reconstruction.prior_fit.smooth_offset`):
  where the table is hard to interpolate (a specular peak, a dark channel)
  rather than one mean; the edge blocks' map is carried out of reach and
  grows with the distance from the reachable region;
- the **change since the preview**: ``|log final - log preview|`` per cell,
  a jackknife-like measure (the preview had 90 % of the readings and fewer
  iterations) of how much a cell depends on which readings there are;
- the **disagreement** of the two fills out of reach (method ``prior``):
  ``fast``'s continuation against the moved prior's fit, where they are
  blended (:func:`~gonio.reconstruction.prior_fit.reconstruct_prior_log`'s ``details``);
- each **reading's sd** where a cell was measured, combined with the
  interpolation map as two independent estimates are (the table there is
  the solver's value, between the reading and its neighbours).

Each region's error variance is a weighted sum of its signals' squares
(:class:`FinalGains`), the weights calibrated region by region on tuning
materials no target scores; the table perturbed by the map is rendered as
the protocol renders (:func:`.error_model.predicted_render_psnr`).  The
figure per region (the PSNR were only that region in error) says where the
error lies: mostly out of reach, which no reading shows, else between the readings in reach::

    residuals = held_out_squares(estimate, eps, cells, values, sigma, {"interpolation": out, "extrapolation": edge})
    details = {}
    table = reconstruct(cells, values, method="prior", prior=prior, sigma=sigma, details=details)
    figures = final_table_estimate(table, preview, cells, values, sigma, reach, residuals, details)
    figures["render_psnr"], figures["regions"]["out_of_reach"]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..reconstruction.geometry import geometric_valid_mask
from .error_model import distance_to_reach, log_eps, log_residuals, log_sigma, predicted_render_psnr

__all__ = ["FinalGains", "SPREAD_WIDTH", "final_error_sd", "final_table_estimate", "held_out_squares"]

#: Width (grid steps) of the Gaussian that spreads the held-out residuals into maps.
SPREAD_WIDTH = 4.0
#: Distance (grid steps) out of reach at which the edge map holds unchanged; its variance grows linearly with it.
EDGE_DISTANCE = 2.0


@dataclass(frozen=True)
class FinalGains:
    """Weights of each region's signals (sd units).

    Calibrated region by region on 16 MERL materials that neither the prior
    nor any target scores (``gonio demo`` at 5 %, auto exposure, the final
    table by ``prior`` from a prior trained without them or the seeds:
    alum-bronze, aluminium, beige-fabric, black-phenolic, blue-acrylic,
    brass, cherry-235, maroon-plastic, nickel, orange-paint, pink-fabric,
    silver-metallic-paint, specular-blue-phenolic, violet-acrylic,
    white-fabric, yellow-matte-plastic), minimising the worst difference
    of the region's predicted PSNR from the truth's; docs/error-estimate.md
    gives the figures.
    """

    #: Measured cells: ``measured`` / sqrt(1/sigma² + 1/(``measured_map`` x interpolation map)²).
    measured: float = 2.76
    measured_map: float = 0.3
    #: Reachable cells without a reading: the change since the preview and the interpolation map.
    reach_change: float = 0.535
    reach_map: float = 0.446
    #: Cells out of reach filled by ``fast`` alone: the edge map (grown with distance) and the change.
    edge_map: float = 1.109
    edge_change: float = 1.109
    #: Cells where the prior's fit is blended in (out of reach, far from readings): the disagreement, the change.
    disagreement: float = 0.258
    blended_change: float = 1.331


def held_out_squares(estimate, eps, cells, values, sigma, masks):
    """Per named mask over ``cells``: ``(cells, (3, n) squares)``, the log estimate's squared residual at
    the held-out readings less the readings' own log variance (floored at 0); the maps' raw material."""
    cells = np.asarray(cells, dtype=np.int64)
    values = np.asarray(values, dtype=float).reshape(-1, 3)
    out = {}
    for name, mask in masks.items():
        held = cells[mask]
        diff, noise = log_residuals(estimate, eps, held, values[mask],
                                    None if sigma is None else np.asarray(sigma).reshape(-1, 3)[mask])
        out[name] = (held, np.maximum(diff * diff - noise * noise, 0.0).T)
    return out


def _spread(residual, targets):
    """``(n, 3)`` sd: a residual set's squares spread to the flat ``targets`` (zeros without residuals)."""
    from ..reconstruction.prior_fit import smooth_offset

    if residual is None or len(residual[0]) == 0 or targets.size == 0:
        return np.zeros((targets.size, 3))
    return np.sqrt(np.maximum(smooth_offset(residual[0], residual[1], SPREAD_WIDTH, targets), 0.0)).T


def _log(table, eps):
    return np.log(np.maximum(np.asarray(table, dtype=float).reshape(-1, 3), 0.0) + eps)


def final_error_sd(table, preview, cells, values, sigma, reach, residuals, details=None, gains=FinalGains()):
    """``((N_CELLS, 3) sd, regions)``: the predicted log error of ``table`` against the truth per cell and
    channel, and the bool masks ``measured``, ``in_reach``, ``out_of_reach`` (the blended cells among them).

    ``preview``: the last preview's table (None: no change term); ``residuals``: :func:`held_out_squares`
    with ``interpolation`` and ``extrapolation``; ``details``: what ``reconstruct(..., details=)`` filled.
    """
    valid = geometric_valid_mask().reshape(-1)
    reach = np.ascontiguousarray(reach, dtype=bool)
    distance = distance_to_reach(reach)
    flat_reach = reach.reshape(-1)
    eps = log_eps(values)
    cells = np.asarray(cells, dtype=np.int64)
    measured = np.zeros(valid.size, dtype=bool)
    measured[cells] = True
    blended = np.zeros(valid.size, dtype=bool)
    disagreement = np.zeros((valid.size, 3))
    if details and len(details.get("blended", ())):
        blended[details["blended"]] = True
        disagreement[details["blended"]] = np.asarray(details["disagreement"]).T
    blended &= ~measured
    change = np.zeros((valid.size, 3)) if preview is None else np.abs(_log(table, eps) - _log(preview, eps))
    sd = np.zeros((valid.size, 3))
    interpolation, extrapolation = residuals.get("interpolation"), residuals.get("extrapolation")
    region = {"measured": measured & valid, "in_reach": valid & flat_reach & ~measured,
              "out_of_reach": valid & ~flat_reach & ~measured}
    interpolation_map = np.zeros((valid.size, 3))
    at = np.flatnonzero(valid & (flat_reach | measured) & ~blended)  # one spread for both regions
    interpolation_map[at] = _spread(interpolation, at)
    at = np.flatnonzero(region["measured"])
    reading_sd = np.maximum(log_sigma(values, sigma, eps), 1e-9)
    order = np.argsort(cells)
    reading_sd = reading_sd[order][np.searchsorted(cells[order], at)]
    near = np.maximum(gains.measured_map * interpolation_map[at], 1e-9)
    sd[at] = gains.measured / np.sqrt(1 / reading_sd ** 2 + 1 / near ** 2)
    at = np.flatnonzero(region["in_reach"] & ~blended)
    sd[at] = np.hypot(gains.reach_change * change[at], gains.reach_map * interpolation_map[at])
    at = np.flatnonzero(region["out_of_reach"] & ~blended)
    grow = np.sqrt(np.maximum(distance[at], 1.0) / EDGE_DISTANCE)[:, None]
    sd[at] = np.hypot(gains.edge_map * grow * _spread(extrapolation or interpolation, at),
                      gains.edge_change * change[at])
    at = np.flatnonzero(blended)  # out of reach, or in reach but far from every reading
    sd[at] = np.hypot(gains.disagreement * disagreement[at], gains.blended_change * change[at])
    return sd, region


def final_table_estimate(table, preview, cells, values, sigma, reach, residuals, details=None,
                         gains=FinalGains()):
    """``{"render_psnr", "regions": {name: PSNR}}``: the predicted Metric 1 of the final ``table`` against
    the truth, and per region (``measured``, ``in_reach``, ``out_of_reach``) the PSNR were only its cells in
    error (:func:`final_error_sd`).  None without held-out residuals."""
    if not residuals or residuals.get("interpolation") is None or len(residuals["interpolation"][0]) == 0:
        return None
    sd, region = final_error_sd(table, preview, cells, values, sigma, reach, residuals, details, gains)
    eps = log_eps(values)
    parts = {name: predicted_render_psnr(table, np.where(mask[:, None], sd, 0.0), eps)
             for name, mask in region.items()}
    return {"render_psnr": predicted_render_psnr(table, sd, eps), "regions": parts}
