"""gonio's own reconstructor: one global, frequency-weighted l1 problem in the DCT domain, solved by FISTA.

:func:`reconstruct_fast_log` takes a mask of the measured cells and the log
table holding their ``log(rho + eps)`` values (see :mod:`.transforms`) and
returns the whole ``(3, 90, 90, 180)`` log table;
:func:`gonio.reconstruction.reconstruct.reconstruct` wraps it with the log
mapping for callers that hold reflectances::

    from gonio.reconstruction.reconstruct import reconstruct
    table = reconstruct(cells, values, method="fast")            # exact readings
    table = reconstruct(cells, values, method="fast", noise=0.01)  # 1 % relative noise

How it works: a smooth warm start (normalised Gaussian convolution of the
samples), then FISTA with continuation on one global 3-D DCT of the log
table, with an l1 penalty that grows with frequency; cells below the horizon
are free variables.  Where the readings leave a blind region (a rig's reach,
a tiny budget), the warm start there comes from a solve on a coarser grid
(:func:`coarse_fill`) when a held-out band at the region's edge says it
predicts better.  :class:`FastSettings` holds the knobs (the defaults are
what every benchmark uses).  With ``noise > 0`` the final penalty is raised
to the noise level and measured cells keep the denoised value.  With
per-reading standard deviations (``sigma``, log domain) each reading's data
step is weighted by its inverse variance and clipped at a few of its
standard deviations (Huber), so noisy readings are smoothed and a glitch
cannot drag the fit.  Why each of these choices: docs/reconstruction.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from .geometry import geometric_valid_mask
from .grid import GRID_SHAPE
from .parallel import RowPool
from .parallel import dct as _dct
from .parallel import idct as _idct
from .solve_progress import SolveProgress, is_weighted


@dataclass(frozen=True)
class FastSettings:
    """Knobs of the ``fast`` solver; the defaults are what every benchmark uses.

    They were chosen once on MERL materials outside the seed's six
    (``gonio bench`` tables show them holding on all 100 MERL and the RGL
    set); nothing is tuned per material.
    """

    iterations: int = 36
    #: Penalty at the first and last iteration, relative to the mean magnitude
    #: of the warm start's DCT coefficients.
    start_penalty: float = 1.0
    final_penalty: float = 0.01
    #: Growth of the penalty with frequency: ``1 + frequency_weight * f/f_max``.
    frequency_weight: float = 10.0
    #: Width (cells) of the Gaussian of the warm start.
    warm_start_sigma: float = 1.5
    #: Final penalty per unit of declared noise (log-domain standard deviation).
    #: Noise on m of N cells puts about ``sigma * sqrt(m / N)`` (0.2 sigma at
    #: 5 %) on each DCT coefficient; with the frequency weights on top, 0.1
    #: removes it without flattening sharp peaks (checked at 1 % and 5 % noise
    #: on a paint and a near-mirror).
    noise_penalty: float = 0.1
    #: Largest over-relaxation of the data step for exact readings: each
    #: iteration moves the measured cells this far towards their readings (1
    #: is plain FISTA).  On the measured cells the error follows
    #: ``e <- (1 - a) * ((1 + f) * e - f * e_previous)`` with FISTA's momentum
    #: ``f``, which is stable only for ``a < 1 + 1 / (1 + 2 f)``; the step is
    #: capped at 95 % of that bound, so it is long while the momentum is
    #: small and falls towards 4/3 as it grows (uncapped, 1.8 diverged at
    #: 50 % sampling).  36 iterations so relaxed match plain FISTA's 40 on
    #: the tuning set (mean render PSNR +0.2 dB at 1 % and 5 %, worst
    #: material within 0.1 dB).  With declared noise the
    #: readings are not to be met exactly and the step stays 1: over-relaxed,
    #: it weakens the denoising (1.5 dB lost at 5 % noise on diffuse
    #: materials).
    relaxation: float = 1.95
    #: With per-reading uncertainties: the final penalty is ``sigma_penalty``
    #: times the ``sigma_quantile`` of the noisy readings' log-domain
    #: standard deviations.  Lower than ``noise_penalty``: the weighted
    #: data step already discounts the noisiest readings (on the tuning
    #: materials at 10 ms, 5 %, 0.05 beat 0.1 by 0.5-0.8 dB and 0.2 by
    #: 1.2-1.9 dB; the median beat the 0.25, 0.75 and 0.9 quantiles).
    sigma_penalty: float = 0.05
    sigma_quantile: float = 0.5
    #: ... and the solve runs this many iterations (None: ``iterations``):
    #: the weighted step is not over-relaxed and needs more (tuning materials,
    #: ``gonio demo`` at 5 %: 72 gained 0.55 dB mean over 36, worst -0.02,
    #: best +1.34; 60 +0.44, 90 +0.62), for about a second more.
    weighted_iterations: int | None = 72
    #: ... and a reading at least as precise as this quantile of them takes
    #: a full data step; a noisier one a step scaled by its inverse variance
    #: relative to it (a weighted least-squares step whose longest weight is
    #: capped there, so a few very precise readings do not shorten the step
    #: of all the others).  Higher quantiles trust noisy readings too much
    #: (0.75: -0.2 to -4.6 dB on the tuning materials).
    share_quantile: float = 0.5
    #: Huber threshold of the data step, in standard deviations of the
    #: reading: a residual beyond it pulls no harder (a glitch cannot drag
    #: the fit).  It opens in proportion to the penalty during the
    #: continuation, so the coarse early iterations still reach real peaks.
    #: On readings without glitches it costs at most 0.15 dB against no clip.
    huber: float = 3.0
    #: A reading's log sd in the data step (its share and Huber threshold, not the penalty) is at least
    #: about this: it is added in quadrature, for what a reading's sigma leaves out (its pose's cell, the
    #: lamp between references, the solver's own representation error).  Without it precise readings
    #: starved the step of slightly noisier ones, and more exposure gave a worse table: on the 16
    #: calibration materials of docs/error-estimate.md (``gonio trial --sensor default --exposure auto``, 5 %)
    #: 0.01 gained 0.16 dB mean at the default budget (worst -0.33, best +0.94; 0.005 +0.09, 0.02 +0.13)
    #: and at 3x the budget 0.87 dB mean on the first eight (brass +1.92, alum-bronze +1.55; blue-acrylic -0.32).
    sigma_floor: float = 0.01
    #: Where readings leave a blind region (a rig's reach, a sparse draw),
    #: the solve starts there from a solve on a grid ``coarse_factor`` times
    #: coarser in each axis, run for ``coarse_iterations``: FISTA fills
    #: cells no reading touches only through the transform, a few cells per
    #: iteration, so 36 iterations leave the far cells near the warm start's
    #: blur (on the tuning materials, reachable 5 %, 150 fine iterations
    #: gained 1-3 dB over 36 and were still rising).  A coarse iteration
    #: costs an eighth of a fine one and reaches twice as far.
    coarse_factor: int = 2
    coarse_iterations: int = 300
    #: The coarse fill replaces the warm start beyond ``coarse_near`` grid
    #: steps from the nearest reading, ramped in over ``coarse_ramp`` more;
    #: near readings the coarse grid is too blunt (used everywhere it cost
    #: 2.6-3.4 dB at 1 %).  Below ``coarse_min_share`` of the valid cells
    #: that far, the coarse solve is skipped (a dense draw: nothing to gain).
    coarse_near: float = 2.0
    coarse_ramp: float = 4.0
    coarse_min_share: float = 0.01
    #: The converged fill is not always the better one: on smooth dielectrics
    #: with a sharp peak (maroon-plastic, blue-acrylic, specular-blue-phenolic)
    #: it cost 1.6-4.7 dB where it gained 1-5 dB on metals, wood and fabric.
    #: So the readings within ``coarse_band_width`` grid steps of the far
    #: cells are held out and predicted from the rest by a fill of
    #: ``coarse_test_short`` and one of ``coarse_iterations`` iterations, on a
    #: grid ``coarse_test_factor`` times coarser; the coarse fill is used only
    #: where the converged one predicts them better.
    coarse_band_width: float = 10.0
    coarse_band_max_share: float = 0.6
    coarse_test_factor: int = 3
    coarse_test_short: int = 50

    def solve_iterations(self, weighted):
        """Iterations of the fine solve: :attr:`weighted_iterations` where readings carry uncertainties."""
        return self.weighted_iterations if weighted and self.weighted_iterations is not None else self.iterations


#: Share of the stability bound of the over-relaxed step that is used.
_STABLE_SHARE = 0.95
#: Boundary modes of the grid axes in filters: theta_h and theta_d end, phi_d wraps by reciprocity.
EDGE_MODES = ("nearest", "nearest", "wrap")


def frequency_weights(weight, shape=GRID_SHAPE, step=1):
    """Penalty weight of every DCT coefficient: ``1 + weight * |f| / f_max`` per axis.

    ``shape``, ``step``: a grid ``step`` times coarser than the table's; a
    coefficient there weighs as the table's coefficient of the same frequency.
    """
    f = [np.arange(n, dtype=np.float32) / np.float32(2 * n * step) for n in shape]
    radius = np.sqrt(f[0][:, None, None] ** 2 + f[1][None, :, None] ** 2 + f[2][None, None, :] ** 2)
    return (1 + np.float32(2 * weight) * radius).astype(np.float32)


def nearest_samples(measured):
    """``(distance, nearest)``: each cell's distance (grid steps) to its nearest measured cell, and that cell's index.

    One Euclidean distance transform; :func:`warm_start` needs the index, and
    a caller that needs both (the ``prior`` blend) computes them once here.
    """
    distance, nearest = ndimage.distance_transform_edt(~measured, return_distances=True, return_indices=True)
    return distance.astype(np.float32), np.ravel_multi_index(tuple(nearest), measured.shape)


def warm_start(measured, logs, sigma, nearest=None):
    """A smooth first estimate of the log table from its measured cells.

    Normalised convolution (Gaussian-weighted mean of the nearby samples)
    where samples are dense enough, blended into a blurred nearest-sample
    fill where they are not.  ``nearest`` (flat index of each cell's nearest
    sample, from :func:`nearest_samples`) saves the distance transform.
    """
    mask = measured.astype(np.float32)
    density = ndimage.gaussian_filter(mask, sigma, mode=EDGE_MODES)
    if nearest is None:
        # Flat index of every cell's nearest sample: one gather per channel
        # instead of three index arrays.
        nearest = ndimage.distance_transform_edt(~measured, return_distances=False, return_indices=True)
        nearest = np.ravel_multi_index(tuple(nearest), measured.shape)
    blend = np.clip(density / (0.5 * mask.mean()), 0, 1)
    inverse_density = np.where(density > 1e-6, 1 / np.maximum(density, 1e-12), 0).astype(np.float32)
    sharp = inverse_density * blend
    out = np.empty(logs.shape, dtype=np.float32)
    for c in range(logs.shape[0]):
        sampled = np.where(measured, logs[c], 0).astype(np.float32)
        smooth = ndimage.gaussian_filter(sampled, sigma, mode=EDGE_MODES)
        far = ndimage.gaussian_filter(sampled.ravel()[nearest], 2 * sigma, mode=EDGE_MODES)
        out[c] = smooth * sharp + (1 - blend) * far
    return out


def _weighted_data(sigma, flat_measured, noise, settings):
    """``(step share (3, m), Huber threshold (3, m), noise level)`` of the weighted data step.

    The share and the threshold see each noisy reading's sd with :attr:`FastSettings.sigma_floor` added in
    quadrature; the noise level (which sets the final penalty) is the readings' own.

    ``None`` when every reading is exact (the data step of today).
    """
    channels = sigma.shape[0]
    s = sigma.reshape(channels, -1)[:, flat_measured].astype(np.float64)
    s = np.where(np.isfinite(s) & (s > 0), s, 0.0)
    if noise > 0:
        s = np.sqrt(s * s + noise * noise)
    noisy = s > 0
    if not noisy.any():
        return None
    level = np.quantile(s[noisy], settings.sigma_quantile)
    s = np.where(noisy, np.sqrt(s * s + settings.sigma_floor ** 2), 1.0)
    full = np.quantile(s[noisy], settings.share_quantile)
    share = np.where(noisy, np.minimum(1.0, (full / s) ** 2), 1.0)
    threshold = np.where(noisy, settings.huber * s, np.inf)
    return share.astype(np.float32), threshold.astype(np.float32), float(level)


def reconstruct_fast_log(measured, logs, noise=0.0, settings=FastSettings(), progress=None, sigma=None,
                         nearest=None, distance=None, fill=None, stages=None):
    """Log table ``(3, *GRID_SHAPE)`` from the measured cells, by weighted-l1 FISTA.

    Parameters
    ----------
    measured : bool array of ``GRID_SHAPE``
    logs : float array ``(3, *GRID_SHAPE)``, read only where ``measured``
    noise : float
        Standard deviation of the samples in the log domain (0: exact).
    settings : FastSettings
    sigma : float array ``(3, *GRID_SHAPE)``, optional
        Log-domain standard deviation of each measured cell's reading (read
        where ``measured``; 0 or NaN: exact).  Each reading then weighs by
        its inverse variance, with a Huber data step (see
        :attr:`FastSettings.sigma_quantile` and :attr:`FastSettings.huber`);
        without it, or with every reading exact, the solve is today's.
    progress, stages : callable, :class:`~.solve_progress.SolveProgress`, optional
        Called with the fraction done over the band test, the coarse fill and the fine solve; or ``stages``
        (shared with :func:`decide_coarse_fill`).
    nearest, distance : arrays of ``GRID_SHAPE``, optional
        Each cell's nearest measured cell and its distance to it
        (:func:`nearest_samples`), if the caller has them already.
    fill : BlindFill, optional
        The decision on the blind region's coarse fill
        (:func:`decide_coarse_fill`), if the caller has made it already.

    Returns
    -------
    float32 array ``(3, *GRID_SHAPE)``: the estimate everywhere, measured
    cells included (the caller decides whether to keep the readings).

    Notes
    -----
    FISTA on the coefficients ``c`` of ``min 0.5 ||M idct(c) - y||^2 +
    penalty * ||w c||_1`` with step 1.  Because the transform is orthonormal
    and ``M`` only picks cells, the gradient step ``c + dct(M (y - idct(c)))``
    equals ``dct(x)`` where ``x`` is ``idct(c)`` with the measured cells
    replaced by their readings (moved past them, for exact readings, by an
    over-relaxed step along the same direction: see
    :attr:`FastSettings.relaxation`).  The loop therefore keeps the
    momentum point in the table domain: each iteration is one scatter, one
    forward and one inverse transform (both in place) and a few in-place
    passes on all cores, with no gather, no residual array and no
    allocation at all (fresh 17 MB arrays each iteration cost page faults).
    """
    if nearest is None or distance is None:
        distance, nearest = nearest_samples(measured)
    stages = stages or SolveProgress(progress, settings, is_weighted(sigma, noise))
    if fill is not None:
        stages.skip("test")  # decided before this call
    start = warm_start(measured, logs, settings.warm_start_sigma, nearest)
    fill = coarse_fill(measured, logs, distance, settings, fill, stages)
    if fill is not None:
        ramp = np.clip((distance - np.float32(settings.coarse_near)) / np.float32(settings.coarse_ramp), 0, 1)
        start += ramp * (fill - start)
    return _solve(measured, logs, start, noise, settings, stages.reporter("fine"), sigma)


@dataclass(frozen=True)
class FillTest:
    """What a held-out band at the blind region's edge says of the two fills (:func:`fill_band_test`).

    ``held``: the flat cells of the held-out readings (sorted); ``observed`` their log readings ``(3, n)``;
    ``short`` and ``converged`` the two fills' predictions of them, blended into the warm start as the solve does.
    """

    held: np.ndarray
    observed: np.ndarray
    short: np.ndarray
    converged: np.ndarray

    @property
    def converged_better(self) -> bool:
        """Whether the converged fill predicts the held-out readings better (mean squared log error)."""
        return bool(np.mean((self.converged - self.observed) ** 2) < np.mean((self.short - self.observed) ** 2))


@dataclass(frozen=True)
class BlindFill:
    """Whether the solve starts the blind region from the coarse fill, and the band test behind it.

    ``test`` is None where none was made (nothing far, no band to hold out,
    the fill switched off).  The ``prior`` blend reads the test to know how
    well ``fast`` itself continues into the blind region.
    """

    wanted: bool
    test: FillTest | None = None


def decide_coarse_fill(measured, logs, distance, settings=FastSettings(), stages=None):
    """The :class:`BlindFill` for these readings.

    No fill where few valid cells are far (:attr:`FastSettings.coarse_min_share`)
    or where a held-out band at the blind region's edge says the short
    continuation predicts it better than the converged one
    (:func:`fill_band_test`); the fill where no band can be held out.
    :attr:`FastSettings.coarse_factor` says why the fill is needed.
    """
    stages = stages or SolveProgress(None, settings, False)
    valid = geometric_valid_mask()
    far = (distance >= settings.coarse_near + settings.coarse_ramp) & valid
    wanted = settings.coarse_factor > 1 and np.count_nonzero(far) >= settings.coarse_min_share * np.count_nonzero(valid)
    test = fill_band_test(measured, logs, np.flatnonzero(far), settings, stages) if wanted else None
    stages.skip("test")
    return BlindFill(wanted and (test is None or test.converged_better), test)


def coarse_fill(measured, logs, distance, settings=FastSettings(), decision=None, stages=None):
    """The log table's fill far from the readings, from a solve on a coarser grid; None where none is wanted.

    ``decision``: the :class:`BlindFill` (:func:`decide_coarse_fill` makes it where it is not given).
    """
    stages = stages or SolveProgress(None, settings, False)
    decision = decision or decide_coarse_fill(measured, logs, distance, settings, stages)
    if not decision.wanted:
        stages.skip("fill")
        return None
    return _coarse_solve(measured, logs, settings.coarse_factor, settings.coarse_iterations, settings,
                         stages.reporter("fill", settings.coarse_factor))


def fill_band_test(measured, logs, far, settings=FastSettings(), stages=None):
    """The :class:`FillTest` of the readings next to the ``far`` flat cells, or None where no band can be held out.

    The band (:func:`~.blind_band.band_readings`) is predicted from the
    other readings by a fill of :attr:`FastSettings.coarse_test_short` and
    one of :attr:`FastSettings.coarse_iterations` iterations, each on a grid
    :attr:`FastSettings.coarse_test_factor` coarser (a quarter of the work
    of the fill itself) and blended into the warm start as the solve
    blends it.
    """
    from .blind_band import band_readings

    cells = np.flatnonzero(measured)
    band = band_readings(cells, far, settings.coarse_band_width, max_share=settings.coarse_band_max_share)
    if band is None:
        return None
    held = cells[band]
    rest = measured.copy()
    rest.reshape(-1)[held] = False
    distance, nearest = nearest_samples(rest)
    start = warm_start(rest, logs, settings.warm_start_sigma, nearest).reshape(logs.shape[0], -1)[:, held]
    ramp = np.clip((distance.reshape(-1)[held] - settings.coarse_near) / settings.coarse_ramp, 0, 1)
    predictions, factor, short = [], settings.coarse_test_factor, settings.coarse_test_short
    for iterations, offset in ((short, 0), (settings.coarse_iterations, short)):
        report = None if stages is None else stages.reporter("test", factor, offset / factor ** 3)
        fill = _coarse_solve(rest, logs, factor, iterations, settings, report)
        predictions.append(start + ramp * (fill.reshape(fill.shape[0], -1)[:, held] - start))
    return FillTest(held, logs.reshape(logs.shape[0], -1)[:, held], *predictions)


def _coarse_solve(measured, logs, factor, iterations, settings, progress=None):
    """``fast`` on a grid ``factor`` times coarser per axis (the readings averaged per block, taken as exact: a
    block's mean is less noisy than its readings, and the fine solve weighs them), brought back to the table's
    grid by linear interpolation."""
    if any(n % factor for n in measured.shape):
        raise ValueError(f"coarse factor {factor} does not divide the grid {measured.shape}")
    coarse = tuple(n // factor for n in measured.shape)
    blocks = (coarse[0], factor, coarse[1], factor, coarse[2], factor)
    counts = measured.reshape(blocks).sum(axis=(1, 3, 5), dtype=np.float32)
    sums = np.where(measured, logs, 0).reshape((logs.shape[0],) + blocks).sum(axis=(2, 4, 6), dtype=np.float64)
    coarse_measured = counts > 0
    coarse_logs = (sums / np.maximum(counts, 1)).astype(np.float32)
    _, nearest = nearest_samples(coarse_measured)
    start = warm_start(coarse_measured, coarse_logs, settings.warm_start_sigma / factor, nearest)
    solved = _solve(coarse_measured, coarse_logs, start, 0.0, replace(settings, iterations=iterations), progress,
                    step=factor)
    return np.stack([ndimage.zoom(channel, factor, order=1, mode="nearest", grid_mode=True) for channel in solved])


def _solve(measured, logs, first, noise, settings, progress=None, sigma=None, step=1):
    """FISTA with continuation from the table ``first`` (see :func:`reconstruct_fast_log`), on a grid of any
    shape ``step`` times coarser than the table's."""
    channels = logs.shape[0]
    flat_measured = np.flatnonzero(measured)
    observed = logs.reshape(channels, -1)[:, flat_measured].astype(np.float32)
    coef = _dct(np.ascontiguousarray(first, dtype=np.float32))
    scale = float(np.mean(np.abs(coef[:, 1:, 1:, 1:])))
    weighted = None if sigma is None else _weighted_data(sigma, flat_measured, noise, settings)
    level = noise if weighted is None else weighted[2]
    factor = settings.noise_penalty if weighted is None else settings.sigma_penalty
    final = max(settings.final_penalty * scale, factor * level)
    start = max(settings.start_penalty * scale, final)
    penalties = np.geomspace(start, final, settings.solve_iterations(weighted is not None)).astype(np.float32)
    weights = frequency_weights(settings.frequency_weight, measured.shape, step)
    relaxation = np.float32(settings.relaxation if noise == 0 and weighted is None else 1.0)
    estimate = _idct(coef)        # idct(c), exact up to rounding (coef is not needed again)
    momentum_point = estimate.copy()
    upper, lower = np.empty_like(weights), np.empty_like(weights)
    shrunk = np.empty_like(estimate)
    t, momentum = 1.0, np.float32(0)

    def shrink(rows, step, penalty):
        # Weighted soft threshold: x - clip(x, -t, t) is sign(x) * max(|x| - t, 0).
        np.multiply(weights[rows], penalty, out=upper[rows])
        np.negative(upper[rows], out=lower[rows])
        np.clip(step[:, rows], lower[rows], upper[rows], out=shrunk[:, rows])
        np.subtract(step[:, rows], shrunk[:, rows], out=step[:, rows])

    def extrapolate(rows, new_estimate, old_estimate, f):
        # FISTA momentum, in the table domain (idct is linear): new + f * (new - old),
        # written over the old estimate, which is not needed any more.
        old = old_estimate[:, rows]
        old -= new_estimate[:, rows]
        old *= -f
        old += new_estimate[:, rows]

    with RowPool(measured.shape[0]) as rows:
        for n, penalty in enumerate(penalties, start=1):
            at_cells = momentum_point.reshape(channels, -1)
            step_length = min(relaxation, np.float32(1 + _STABLE_SHARE / (1 + 2 * momentum)))
            if weighted is not None:
                share, threshold, _ = weighted
                here = at_cells[:, flat_measured]
                opening = np.float32(penalty / final)
                pull = np.clip(observed - here, -threshold * opening, threshold * opening)
                at_cells[:, flat_measured] = here + share * pull
            elif step_length <= 1:
                at_cells[:, flat_measured] = observed
            else:
                here = at_cells[:, flat_measured]
                at_cells[:, flat_measured] = here + step_length * (observed - here)
            # Both transforms work in place (scipy does for contiguous float32
            # with overwrite_x), so the loop allocates nothing: two tables
            # take turns as the estimate and the momentum point.
            step = _dct(momentum_point)
            rows.map(shrink, step, penalty)
            new_estimate = _idct(step)
            t_next = (1 + np.sqrt(1 + 4 * t * t)) / 2
            momentum = np.float32((t - 1) / t_next)
            rows.map(extrapolate, new_estimate, estimate, momentum)
            momentum_point, estimate, t = estimate, new_estimate, t_next
            if progress is not None:
                progress(n)
    return estimate
