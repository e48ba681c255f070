"""One entry point for every reconstructor: measured cells in, full table out.

Both methods share the edges: validation of what the user passes, the log
mapping, and the finishing rules (measured cells keep their readings unless
noise is declared; cells below the horizon are written as MERL's -1).
With per-reading standard deviations (``sigma``) the ``fast`` solve weighs
each reading by its uncertainty in the log domain and exact readings
(``sigma`` 0 or NaN) are still kept as measured.
"""

from __future__ import annotations

import numpy as np

from .fast import FastSettings, reconstruct_fast_log
from .geometry import geometric_valid_mask
from .grid import CHANNEL_SCALE, GRID_SHAPE, N_CELLS, TABLE_SHAPE
from .paper import DEFAULT_PAPER_BLOCK, block_count, reconstruct_paper_log
from .transforms import floored, from_log, log_offsets, to_log

METHODS = ("fast", "paper", "pca", "prior")
#: Methods that need a learned prior (:mod:`.prior`).
PRIOR_METHODS = ("pca", "prior")
DEFAULT_METHOD = "fast"
#: Default declared noise: exact samples, kept as measured.
DEFAULT_NOISE = 0.0

#: What a cell below the horizon holds, in reflectance: -1 in MERL's file units.
MISSING = -CHANNEL_SCALE


def _check_sigma(sigma, shape, method):
    """``sigma`` as a float array of ``shape`` with NaN for exact, or None when every reading is exact."""
    if sigma is None:
        return None
    sigma = np.asarray(sigma, dtype=float)
    if sigma.shape != shape:
        raise ValueError(f"sigma must have shape {shape}, one standard deviation per value; got {sigma.shape}")
    if np.any(sigma < 0) or np.any(np.isinf(sigma)):
        raise ValueError("sigma must be finite standard deviations >= 0 (0 or NaN: an exact reading)")
    if not np.any(sigma > 0):
        return None
    if method not in ("fast", "prior"):
        raise ValueError(f"per-reading sigma is supported by methods 'fast' and 'prior', not {method!r}; "
                         "declare a single relative noise instead")
    return sigma


def _check(cells, values, valid, method, noise):
    if method not in METHODS:
        raise ValueError(f"method {method!r} is unknown; choose one of {', '.join(METHODS)}")
    if not np.isfinite(noise) or noise < 0:
        raise ValueError(f"noise {noise} must be a finite standard deviation >= 0")
    cells = np.asarray(cells)
    if cells.ndim != 1 or cells.size == 0 or not np.issubdtype(cells.dtype, np.integer):
        raise ValueError("cells must be a non-empty 1-D array of integer flat cell indices")
    if cells.min() < 0 or cells.max() >= N_CELLS:
        raise ValueError(f"cell indices must lie in [0, {N_CELLS}); got {cells.min()}..{cells.max()}")
    if np.unique(cells).size != cells.size:
        raise ValueError("cells are repeated; average repeated readings of a cell before reconstructing")
    values = np.asarray(values, dtype=float)
    if values.shape != (cells.size, 3):
        raise ValueError(f"values must have shape ({cells.size}, 3), one RGB reading per cell; got {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{np.count_nonzero(~np.isfinite(values))} values are NaN or infinite")
    valid = geometric_valid_mask() if valid is None else np.asarray(valid, dtype=bool)
    if valid.shape != GRID_SHAPE:
        raise ValueError(f"valid mask has shape {valid.shape}, expected {GRID_SHAPE}")
    outside = np.count_nonzero(~valid.ravel()[cells])
    if outside:
        raise ValueError(f"{outside} cells are below the horizon (not valid) and cannot be measured")
    return cells, values, valid


def reconstruct(cells, values, *, method=DEFAULT_METHOD, noise=DEFAULT_NOISE, valid=None,
                progress=None, sigma=None, prior=None, details=None, reach=None, **options):
    """Full table ``(90, 90, 180, 3)`` from readings of some of its cells.

    Parameters
    ----------
    cells : int array ``(m,)``
        Flat indices (C order over ``(theta_h, theta_d, phi_d)``) of the
        measured cells, each once.
    values : float array ``(m, 3)``
        Their RGB reflectance.
    method : {"fast", "paper", "pca", "prior"}
        ``fast`` (default) is gonio's global weighted-l1 FISTA solver;
        ``paper`` is the seed paper's block-wise SPGL1, our baseline;
        ``pca`` is Nielsen et al.'s ridge fit of a learned prior's
        components, and ``prior`` the prior's fit with ``fast``'s l1 solve
        of the material's own detail on top (:mod:`.prior_fit`).  Both
        need ``prior``.
    noise : float
        Relative standard deviation of a reading (0.01 = 1 %).  With 0 (the
        default) measured cells keep their readings exactly; otherwise they
        get the reconstruction's denoised value.
    valid : bool array ``(90, 90, 180)``, optional
        Cells to fill; default: both directions above the horizon.  The rest
        come back as MERL's missing value (-1 in file units).
    progress : callable, optional
        Called with a fraction in [0, 1] as the work advances.
    sigma : float array ``(m, 3)``, optional
        Standard deviation of each value (same units; 0 or NaN: exact).
        ``fast`` then weighs each reading by its inverse variance in the log
        domain (``sigma / (rho + eps)``) with a data step robust to a few
        readings far outside their uncertainty; noisy readings get the
        reconstruction's value, exact ones keep theirs.  None, or all exact:
        the same table as without it.
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        The learned prior of ``pca`` and ``prior``.
    details : dict, optional
        With ``prior``: filled with where the prior's fit was blended in and
        how far it disagreed with ``fast`` there
        (:func:`~.prior_fit.reconstruct_prior_log`); other methods leave it empty.
    reach : bool array ``(90, 90, 180)``, optional
        The cells the rig can reach.  With ``prior``, the cells just out of
        reach then get the readings' local trend carried past the edge
        (:mod:`.edge_trend`); other methods do not use it.
    **options
        For ``paper``: ``block``.  For ``pca`` and ``prior``: ``prior_settings``
        (a :class:`~gonio.reconstruction.prior_fit.PriorSettings`).  For ``fast``: ``settings`` (a
        :class:`~gonio.reconstruction.fast.FastSettings`) or its fields.
    """
    cells, values, valid = _check(cells, values, valid, method, noise)
    sigma = _check_sigma(sigma, values.shape, method)
    if method in PRIOR_METHODS and prior is None:
        raise ValueError(f"method {method!r} needs a learned prior (prior=...); see gonio prior train")
    measured, logs, eps = log_table(cells, values, robust=(method != "paper"))
    # A reading with relative error s moves log(rho + eps) by at most about s.
    log_noise = float(noise)
    if method == "fast":
        settings = options.pop("settings", None) or FastSettings(**options)
        estimate = reconstruct_fast_log(measured, logs, noise=log_noise, settings=settings,
                                        progress=progress, sigma=log_sigma_table(cells, values, sigma, eps))
    elif method in PRIOR_METHODS:
        estimate = _prior_log_estimate(method, prior, cells, values, measured, logs, eps, noise, sigma, progress,
                                       options, details, reach)
    else:
        block = tuple(options.pop("block", DEFAULT_PAPER_BLOCK))
        total = block_count(block)
        report = None if progress is None else (lambda n: progress(n / total))
        estimate = reconstruct_paper_log(measured, logs, noise=log_noise, block=block,
                                         progress=report, **options)
    if noise != 0:
        return table_from_log(estimate, eps, valid)
    keep = None if sigma is None else ~(sigma > 0)
    return table_from_log(estimate, eps, valid, cells, values, keep)


def _prior_log_estimate(method, prior, cells, values, measured, logs, eps, noise, sigma, progress, options,
                        details=None, reach=None):
    """The log estimate ``(3, *GRID_SHAPE)`` of the methods that use a learned prior (``pca``, ``prior``)."""
    from .prior_fit import PriorSettings, pca_coefficients, prior_log_table, reconstruct_prior_log

    settings = options.pop("prior_settings", None) or PriorSettings()
    if options:
        raise ValueError(f"method {method!r} takes no option {', '.join(sorted(options))}")
    if method == "pca":
        estimate = prior_log_table(prior, pca_coefficients(prior, cells, values, settings.ridge, eps), eps)
        if progress is not None:
            progress(1.0)
    else:
        estimate = reconstruct_prior_log(prior, cells, values, measured, logs, eps, noise=float(noise),
                                         sigma_log=log_sigma_table(cells, values, sigma, eps), sigma=sigma,
                                         settings=settings, progress=progress, details=details, reach=reach)
    return estimate


def log_sigma_table(cells, values, sigma, eps):
    """Log-domain standard deviations ``(3, *GRID_SHAPE)`` of readings (``None`` for ``None``).

    ``sigma / (floored(rho) + eps)`` per channel, the first-order spread of
    :func:`~.transforms.to_log`; exact readings (0 or NaN) hold 0.
    """
    if sigma is None:
        return None
    spread = np.where(sigma > 0, sigma, 0.0) / (floored(values, eps) + eps)
    table = np.zeros((3,) + GRID_SHAPE, dtype=np.float32)
    table.reshape(3, -1)[:, cells] = spread.T
    return table


def log_table(cells, values, robust=True):
    """``(measured mask, log table (3, *GRID_SHAPE), eps)``: what a solver starts from.

    ``values`` go into the log domain with their channel's ``eps``
    (:func:`~.transforms.log_offsets`, robust for ``fast``); cells not
    measured hold 0 and are never read.
    """
    eps = log_offsets(values, robust=robust)
    logs = np.zeros((3,) + GRID_SHAPE, dtype=np.float64)
    logs.reshape(3, -1)[:, cells] = to_log(values, eps).T
    measured = np.zeros(N_CELLS, dtype=bool)
    measured[cells] = True
    return measured.reshape(GRID_SHAPE), logs, eps


def table_from_log(estimate, eps, valid, cells=None, values=None, keep=None):
    """The MERL-shaped table ``(90, 90, 180, 3)`` of a log estimate ``(3, *GRID_SHAPE)``.

    With ``cells`` and ``values`` the measured cells keep their readings
    (only where the bool ``(m, 3)`` ``keep`` is true, if given); cells
    outside ``valid`` get MERL's missing value.
    """
    # exp in the solver's float32 (its values carry float32 error anyway),
    # straight into the float64 table's channel planes.
    table = np.empty(TABLE_SHAPE)
    for c in range(3):
        table[..., c] = from_log(estimate[c], estimate.dtype.type(eps[c]))
    if values is not None and keep is None:
        table.reshape(-1, 3)[cells] = np.maximum(values, 0.0)
    elif values is not None:
        flat = table.reshape(-1, 3)
        flat[cells] = np.where(keep, np.maximum(values, 0.0), flat[cells])
    table[~valid] = MISSING
    return table
