"""Reconstructions that use a learned prior (:mod:`.prior`): Nielsen's ``pca`` and gonio's combined ``prior``.

``pca`` is the baseline of Nielsen, Jensen and Ramamoorthi (2015): map the
readings, solve ridge-regularised least squares for the coefficients of the
prior's components, and map the whole table back.  It needs very few
readings, but it can only say what the database can say.

``prior`` combines the two worlds.  ``fast`` solves the readings as it
always does, and keeps every cell it can see from nearby readings; the
prior's fit, moved onto the readings by a smooth offset, fills what lies
far from every reading (a rig's blind region, the gaps of a tiny budget).
So it cannot lose to ``fast`` where readings are dense, and it knows how
real materials behave where they are missing.  The prior's coefficients
are a Bayesian (MAP) estimate: each component is weighted by its variance
over the training materials and each reading by what the components cannot
explain at its cell plus its own noise, so no ridge constant needs
choosing.  With a prior trained in the ``log`` mapping (the default of
:func:`~.prior.train_prior`) the fit lives in ``fast``'s own log domain::

    from gonio.reconstruction.prior import Prior
    from gonio.reconstruction.reconstruct import reconstruct

    prior = Prior.load("prior.npz")
    table = reconstruct(cells, values, method="prior", prior=prior)
    table = reconstruct(cells, values, method="pca", prior=prior)
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .blind_band import band_readings, coarse_blocks
from .edge_trend import EdgeSettings, blend_edge_trend
from .fast import FastSettings, decide_coarse_fill, reconstruct_fast_log
from .grid import GRID_SHAPE
from .prior import Prior, PriorError, _valid_flat, cosine_weights, valid_position
from .solve_progress import SolveProgress, is_weighted
from .transforms import to_log

__all__ = ["PriorSettings", "fit_coefficients", "pca_coefficients", "predict_mapped", "prior_log_table",
           "prior_log_values", "reconstruct_prior_log", "smooth_offset"]


@dataclass(frozen=True)
class PriorSettings:
    """Knobs of the prior fits; the defaults are what every benchmark uses.

    Chosen on MERL materials outside the six seeds and outside the
    benchmark's folds' test materials (docs/prior.md says which).
    """

    #: ``pca``: the ridge ``eta`` on the components scaled by their training standard deviations (Nielsen's
    #: "scaled eigenvectors"), a noise variance in mapped units: chosen on the eight tuning materials at 20
    #: cells (0.01 to 1 tried; 0.03 best over all cells, within 0.2 dB of the best on the reachable ones).
    ridge: float = 0.03
    #: ``prior``: a reading's model error variance is this times the training residual at its cell ...
    residual_gain: float = 4.0
    #: ... and at least this (mapped log units squared).
    residual_floor: float = 1e-3
    #: ``prior``: the prior's fit takes over beyond this distance (grid steps) to the nearest reading ...
    near: float = 3.0
    #: ... blending in over this many more steps,
    ramp: float = 3.0
    #: with its offset to the readings spread by a Gaussian of this width (grid steps).
    offset_width: float = 3.0
    #: The prior's share far from every reading; the rest is ``fast``'s smooth continuation.  Two
    #: estimates with errors of a size averaged: on the tuning materials at 5 % of the reachable cells,
    #: 0.5 was never more than 0.3 dB below ``fast`` where 1 was up to 3.4 dB below (and gained 1.4 dB
    #: at most where 1 gained 3); at 0.1 % 1 is 0.4 dB better on average.
    share: float = 0.5
    #: The prior's share is measured per material where a blind region is (a rig's reach): the readings
    #: within ``band_width`` grid steps of the cells beyond ``near + ramp`` are held out, ``fast``'s smooth
    #: continuation and the moved prior predict them from the rest, and the share of the prior that best predicts
    #: them, ``s``, sets the share: ``band_gain * (s - band_offset) / (1 - band_offset)``, in
    #: [0, 1].  Chosen on the 16 tuning materials of docs/error-estimate.md (a prior trained without them),
    #: at 5 % of the reachable cells read through the sensor model: +0.13 dB mean over the fixed ``share``,
    #: at worst 0.16 dB below it (the fixed share was up to 1.9 dB below the best one).  Held out (the six
    #: seeds and the built-ins, default prior): +0.50 dB mean, at worst 0.24 dB below; fabric +3.2 dB and
    #: chrome-steel +1.3 dB, whose grazing cells the database describes badly.
    band_width: float = 10.0
    band_gain: float = 0.6
    band_offset: float = 0.1
    #: No band test where the band would hold more than this share of the readings (a tiny budget: the blind
    #: region is everywhere) or fewer than ``band_min`` readings: there the fixed ``share`` holds.
    band_max_share: float = 0.3
    band_min: int = 200
    #: With fewer than ``band_min`` readings (a budget of a few dozen cells: the blind region is everywhere and
    #: ``fast``'s continuation of so few readings is poor) the prior's share far away is ``sparse_share``, and it
    #: takes over from ``sparse_near`` grid steps, blending in over ``sparse_ramp`` more.  On the eight tuning
    #: materials at 20 optimal cells that gained 10.2 dB mean over ``share`` from ``near`` (every cell; 10.3
    #: on the reachable ones), and beat a share measured by a five-fold hold-out of the readings on all 16
    #: (+0.7 and +0.5 dB mean); at 100 it was level with the hold-out (+0.2, -0.0 dB).
    sparse_share: float = 1.0
    sparse_near: float = 1.0
    sparse_ramp: float = 2.0
    #: Where fewer than this share of the valid cells lie beyond ``near`` (5 % random over every cell: 0.3 %,
    #: each at most 2.4 steps beyond), the prior's fit is not made and the table is ``fast``'s: on the tuning
    #: materials the blend changed Metric 1 by under 0.001 dB there, for a fifth of a second of work.
    min_blended_share: float = 0.01


def _design(prior, cells):
    position = valid_position(cells)
    if np.any(position < 0):
        raise PriorError("a measured cell lies below the horizon")
    # C order: BLAS forms the normal matrices of a (cells, k) array in C order several times faster.
    return position, np.ascontiguousarray(prior.components[:, position].T, dtype=np.float64)


def pca_coefficients(prior, cells, values, ridge=PriorSettings.ridge, eps=None):
    """Coefficients ``(3, k)`` by Nielsen's ridge on the scaled components, per channel.

    As in the paper's reference code: the components are scaled by their
    training standard deviations, ``Q~ = Q diag(sqrt(var))``, only the
    leading ``n`` of them are used for ``n`` readings, and ``min ||Q~_S x -
    (y - mu_S)||^2 + eta ||x||^2`` is solved for ``x`` (``c = sqrt(var) x``;
    the coefficients past ``n`` are 0).  The scaling is what makes the ridge
    a prior: a component the database barely varies along costs more.
    """
    position, q = _design(prior, cells)
    target = prior.map_values(cells, values, eps) - prior.mean[position, None]
    used = min(len(position), prior.n_components)
    scale = np.sqrt(prior.variances[:used])
    scaled = q[:, :used] * scale
    x = np.linalg.solve(scaled.T @ scaled + ridge * np.eye(used), scaled.T @ target)
    out = np.zeros((3, prior.n_components))
    out[:, :used] = (x * scale[:, None]).T
    return out


def fit_coefficients(prior, cells, values, sigma=None, settings=PriorSettings(), eps=None):
    """MAP coefficients ``(3, k)``: Gaussian components of the prior's variances, readings of their error.

    A reading's variance in the mapped domain is what the components leave
    at its cell (the training residual, times
    :attr:`PriorSettings.residual_gain`, at least
    :attr:`PriorSettings.residual_floor`) plus its own noise (``sigma``
    mapped to first order).
    """
    position, q = _design(prior, cells)
    target = prior.map_values(cells, values, eps) - prior.mean[position, None]
    model = np.maximum(settings.residual_gain * prior.residual[position].astype(np.float64), settings.residual_floor)
    noise = 0.0 if sigma is None else prior.map_sigma(cells, values, sigma, eps) ** 2
    weight = np.broadcast_to(1.0 / (model[:, None] + noise), target.shape)
    inverse_prior = np.diag(1.0 / prior.variances)
    out = np.empty((3, q.shape[1]))
    for c in range(3):
        root = np.sqrt(weight[:, c])
        qw = q * root[:, None]
        out[c] = np.linalg.solve(qw.T @ qw + inverse_prior, qw.T @ (root * target[:, c]))
    return out


def predict_mapped(prior, coefficients):
    """Mapped values ``(D, 3)`` of every valid cell for coefficients ``(3, k)``."""
    mapped = coefficients.astype(np.float32) @ prior.components
    mapped += prior.mean
    return mapped.T.astype(np.float64)


def prior_log_table(prior, coefficients, eps):
    """``fast``'s log table ``(3, *GRID_SHAPE)`` of the prior's fit: ``log(rho + eps)``, smooth below the horizon.

    Cells below the horizon are free in the solve; they get the log of eps
    (the solve's residual there is free too).
    """
    mapped = predict_mapped(prior, coefficients)
    logs = np.empty((3,) + GRID_SHAPE, dtype=np.float32)
    flat = logs.reshape(3, -1)
    if prior.mapping == "log":
        for c in range(3):
            flat[c] = np.log(eps[c])
            flat[c, _valid_flat()] = np.maximum(mapped[:, c], np.log(eps[c]))
        return logs
    rho = prior.unmap(mapped)
    for c in range(3):
        flat[c] = np.log(eps[c])
        flat[c, _valid_flat()] = to_log(rho[:, c], eps[c])
    return logs


def reconstruct_prior_log(prior: Prior, cells, values, measured, logs, eps, *, noise=0.0, sigma_log=None,
                          sigma=None, settings=PriorSettings(), fast_settings=None, progress=None, details=None,
                          reach=None, edge_settings=None):
    """``fast``'s log table ``(3, *GRID_SHAPE)`` by the combined method.

    ``measured``, ``logs`` (the readings in ``fast``'s log domain) and
    ``eps`` are what :func:`~.reconstruct.log_table` made of ``cells`` and
    ``values``; ``sigma`` the readings' sd (reflectance units) and
    ``sigma_log`` their log-domain table, as ``fast`` takes it.

    How: ``fast`` solves the readings as always; the prior's fit, moved
    onto the readings by a smooth offset (the fit's residual at the
    readings, spread by normalised convolution and carried outwards from
    the nearest reading, :func:`smooth_offset`), takes over where the
    nearest reading is far: beyond :attr:`PriorSettings.near` grid steps it
    blends in over :attr:`PriorSettings.ramp` more, up to a share measured
    on a band of held-out readings next to that region (see
    :attr:`PriorSettings.band_width`), or :attr:`PriorSettings.share` where
    no band can be held out.  With fewer readings than a band needs
    (:attr:`PriorSettings.band_min`, a budget of a few dozen cells) it
    takes over nearer, with the share of :attr:`PriorSettings.sparse_share`.
    The fit is evaluated only at the valid
    cells it blends into, on a second core while ``fast`` solves; where
    hardly any valid cell is that far from a reading
    (:attr:`PriorSettings.min_blended_share`) the result is ``fast``'s.
    ``progress`` is called with the fraction of ``fast``'s work done
    (:class:`~.solve_progress.SolveProgress`).  With the rig's ``reach``
    (bool ``(*GRID_SHAPE)``), the cells just out of it then get the
    readings' local trend carried past the edge (:mod:`.edge_trend`,
    ``edge_settings``).

    ``details``: a dict to receive what the two estimates say of the
    table's error where they are blended: ``"blended"`` (the flat cells),
    ``"share"`` (the prior's share there) and ``"disagreement"`` (``(3, n)``
    float32: how far the moved prior's log value lies from ``fast``'s),
    ``"band_share"`` (the share the band measured, None without a test)
    and ``"top_share"`` (the share used far from every reading): the error
    estimate's measure of the cells no reading shows
    (:mod:`gonio.acquisition.error_model`).  Empty arrays where nothing is blended.
    ``"edge_trend"``: the flat cells the local trend went into (empty without a reach).
    """
    from .fast import nearest_samples

    distance, nearest = nearest_samples(measured)
    fast_settings = fast_settings or FastSettings()
    sparse = len(cells) < settings.band_min
    near, width = (settings.sparse_near, settings.sparse_ramp) if sparse else (settings.near, settings.ramp)
    ramp = np.clip((distance.reshape(-1)[_valid_flat()] - near) / width, 0.0, 1.0)
    blended = np.flatnonzero(ramp > 0)
    if blended.size <= settings.min_blended_share * ramp.size:
        if details is not None:
            details.update(blended=np.zeros(0, np.int64), share=np.zeros(0), disagreement=np.zeros((3, 0), np.float32))
        estimate = reconstruct_fast_log(measured, logs, noise=noise, settings=fast_settings, progress=progress,
                                        sigma=sigma_log, nearest=nearest, distance=distance)
        return _past_the_edge(estimate, cells, logs, eps, reach, edge_settings, details)
    targets = _valid_flat()[blended]
    cells = np.asarray(cells, dtype=np.int64)
    # The prior's two fits need nothing of fast's: on a second core they are ready when its solve is.  Only
    # the share's last step, a comparison on the band, waits for fast's blind-region decision.
    with ThreadPoolExecutor(1, thread_name_prefix="gonio-prior-fit") as pool:
        moved = pool.submit(_moved_prior_log, prior, cells, values, sigma, settings, eps, logs, targets)
        band_fit = pool.submit(_band_prior, prior, cells, values, sigma, settings, eps, logs, distance, ramp,
                               fast_settings.warm_start_sigma)
        stages = SolveProgress(progress, fast_settings, is_weighted(sigma_log, noise))
        fill = decide_coarse_fill(measured, logs, distance, fast_settings, stages)
        estimate = reconstruct_fast_log(measured, logs, noise=noise, settings=fast_settings, sigma=sigma_log,
                                        nearest=nearest, distance=distance, fill=fill, stages=stages)
        base = moved.result()
        band = _band_share(band_fit.result(), logs, fill)
    top, measured_share = (settings.sparse_share if sparse else settings.share), None
    if band is not None:
        measured_share = band
        top = float(np.clip(settings.band_gain * (band - settings.band_offset) / (1 - settings.band_offset), 0.0, 1.0))
    share = top * ramp[blended]
    flat = estimate.reshape(3, -1)
    here = flat[:, targets]
    flat[:, targets] = here + share.astype(np.float32) * (base - here)
    if details is not None:
        details.update(blended=targets, share=share, disagreement=np.abs(base - here).astype(np.float32),
                       band_share=measured_share, top_share=top)
    return _past_the_edge(estimate, cells, logs, eps, reach, edge_settings, details)


def _past_the_edge(estimate, cells, logs, eps, reach, edge_settings, details):
    """``estimate`` with the readings' local trend past the reach's edge (:mod:`.edge_trend`), if a reach is known."""
    changed = np.zeros(0, dtype=np.int64)
    if reach is not None:
        changed = blend_edge_trend(estimate, cells, logs, eps, reach, _valid_flat(), edge_settings or EdgeSettings())
    if details is not None:
        details["edge_trend"] = changed
    return estimate


def _band_prior(prior, cells, values, sigma, settings, eps, logs, distance, ramp, warm_sigma):
    """The band of held-out readings next to the blind region and both fits' predictions there, or None.

    The band: the readings within :attr:`PriorSettings.band_width` of the valid cells beyond ``near +
    ramp`` (:func:`~.blind_band.band_readings`); None where there are too few or too many of them for a
    test.  Returns ``(held, moved, smooth)``: the band's flat cells, the ``(3, n)`` log values the prior,
    fitted to the other readings and moved onto them (:func:`_moved_prior_log`), predicts there, and
    ``fast``'s smooth continuation of the other readings there (:func:`smooth_offset` of the readings
    themselves, spread as its warm start spreads them): on the tuning materials the share it gives is
    within 0.05 of the one a 12-iteration solve gives, and within 0.02 of the full-grid warm start's, at a
    tenth of either's cost.
    """
    far = np.zeros(distance.size, dtype=bool)
    far[_valid_flat()] = ramp >= 1.0
    band = band_readings(cells, np.flatnonzero(far), settings.band_width, settings.band_min, settings.band_max_share)
    if band is None:
        return None
    rest = np.ones(cells.size, dtype=bool)
    rest[band] = False
    held = cells[band]
    moved = _moved_prior_log(prior, cells[rest], values[rest], None if sigma is None else sigma[rest], settings,
                             eps, logs, held)
    smooth = smooth_offset(cells[rest], logs.reshape(3, -1)[:, cells[rest]], warm_sigma, held)
    return held, moved, smooth


def _band_share(band_fit, logs, fill=None):
    """The prior's share that best predicts the held-out band of ``band_fit`` (:func:`_band_prior`), or None.

    ``fast``'s prediction of the band is the one its own continuation makes: where it fills the blind
    region from the coarse grid (``fill``, a :class:`~.fast.BlindFill`), the converged fill's prediction
    of the same band, which its test has made already; elsewhere its smooth continuation.  The share is
    the least-squares mix of the two predictions, in [0, 1]; None where no band could be held out.
    """
    if band_fit is None:
        return None
    held, moved, smooth = band_fit
    fast = _fast_band_prediction(fill, held)
    if fast is None:
        fast = smooth
    y = logs.reshape(3, -1)[:, held]
    d = moved - fast
    norm = float(np.sum(d * d))
    return float(np.clip(np.sum(d * (y - fast)) / norm, 0.0, 1.0)) if norm > 0 else 0.0


def _fast_band_prediction(fill, held):
    """``(3, n)``: the converged coarse fill's prediction at the flat ``held`` cells, where ``fast`` takes that
    fill and its band test holds out every one of them; else None."""
    if fill is None or not fill.wanted or fill.test is None:
        return None
    at = np.searchsorted(fill.test.held, held)
    if np.any(at >= fill.test.held.size) or np.any(fill.test.held[np.minimum(at, fill.test.held.size - 1)] != held):
        return None
    return fill.test.converged[:, at].astype(np.float64)


def prior_log_values(prior, coefficients, eps, cells):
    """``fast``'s log values ``(3, n)`` of the prior's fit at valid flat ``cells`` (as :func:`prior_log_table`)."""
    position = valid_position(cells)
    mapped = (coefficients.astype(np.float32) @ prior.components[:, position]).astype(np.float64)
    mapped += prior.mean[position]
    floor = np.log(np.asarray(eps, dtype=np.float64))[:, None]
    if prior.mapping == "log":
        return np.maximum(mapped, floor)
    w = cosine_weights()[position].astype(np.float64)
    ref = prior.reference[position].astype(np.float64)
    weighted = np.exp(mapped) * (ref + prior.epsilon) - prior.epsilon
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(w > 0, np.maximum(weighted, 0.0) / w, 0.0)
    return np.stack([to_log(rho[c], eps[c]) for c in range(3)])


def _moved_prior_log(prior, cells, values, sigma, settings, eps, logs, targets):
    """``(3, n)``: the prior's fit at the flat ``targets``, moved onto the readings by its residual's smooth offset."""
    coefficients = fit_coefficients(prior, cells, values, sigma, settings, eps)
    cells = np.asarray(cells, dtype=np.int64)
    residual = logs.reshape(3, -1)[:, cells] - prior_log_values(prior, coefficients, eps, cells)
    return prior_log_values(prior, coefficients, eps, targets) + smooth_offset(cells, residual,
                                                                                 settings.offset_width, targets)


#: The offset is smooth over several grid steps, so it is spread on a grid of this many cells per block edge.
OFFSET_COARSENING = 2


def smooth_offset(cells, residual, width, targets):
    """``(3, n)``: residuals ``(3, m)`` at the flat ``cells`` spread to the flat ``targets``.

    A normalised Gaussian convolution of ``width`` grid steps where readings
    are dense, blended into the residual of the nearest reading (blurred
    twice as wide) where they are not, as ``fast``'s warm start spreads its
    readings.  The offset varies over several grid steps, so it is computed
    on a grid coarser by :data:`OFFSET_COARSENING` per axis (each block
    holding the sum of its readings' residuals) and read at the targets by
    trilinear interpolation (``phi_d`` wraps): eight times less work than
    on the full grid, off the full-grid spread by far less than the spread
    itself is off the truth.
    """
    from scipy import ndimage

    from .fast import EDGE_MODES

    f = OFFSET_COARSENING
    coarse, blocks = coarse_blocks(np.asarray(cells, dtype=np.int64), f)
    block = np.ravel_multi_index(blocks, coarse)
    size = int(np.prod(coarse))
    count = np.bincount(block, minlength=size).astype(np.float32).reshape(coarse)
    occupied = count > 0
    w = width / f
    density = ndimage.gaussian_filter(count, w, mode=EDGE_MODES)
    blend = np.clip(density / (0.5 * count.mean()), 0, 1)
    sharp = np.where(density > 1e-6, blend / np.maximum(density, 1e-12), 0).astype(np.float32)
    nearest = ndimage.distance_transform_edt(~occupied, return_distances=False, return_indices=True)
    nearest = np.ravel_multi_index(tuple(nearest), coarse)
    ti, tj, tk = np.unravel_index(np.asarray(targets, dtype=np.int64), GRID_SHAPE)
    # A fine cell's centre in the coarse grid's coordinates; one wrapped plane on each side of phi_d.
    at = np.stack([(ti + 0.5) / f - 0.5, (tj + 0.5) / f - 0.5, (tk + 0.5) / f - 0.5 + 1])
    out = np.empty((residual.shape[0], at.shape[1]))
    for c in range(residual.shape[0]):
        sums = np.bincount(block, weights=residual[c], minlength=size).astype(np.float32).reshape(coarse)
        mean = np.where(occupied, sums / np.maximum(count, 1), 0).astype(np.float32)
        smooth = ndimage.gaussian_filter(sums, w, mode=EDGE_MODES)
        far = ndimage.gaussian_filter(mean.ravel()[nearest].reshape(coarse), 2 * w, mode=EDGE_MODES)
        offset = smooth * sharp + (1 - blend) * far
        offset = np.concatenate([offset[..., -1:], offset, offset[..., :1]], axis=2)
        out[c] = ndimage.map_coordinates(offset, at, order=1, mode="nearest")
    return out
