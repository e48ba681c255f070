"""Optimal cells for a tiny budget: where to measure so a learned prior's fit is well posed.

With a few dozen readings, *which* cells are read matters.  The ``pca``
fit (:mod:`.prior_fit`) solves ridge least squares for the coefficients of
the prior's components from the rows ``Q_S`` of the component matrix at
the measured cells; the cells decide how well that system is posed.
Like that fit, the design works on the components scaled by their training
standard deviations (``Q~ = Q diag(sqrt(var))``, Nielsen's scaled
eigenvectors), so a direction the database hardly varies along counts
little.  :func:`optimal_cells` chooses the cells greedily, one at a time,
by one of three criteria (``M = Q~_S^T Q~_S + eta I``, ``eta`` the ``pca``
fit's ridge):

``"iopt"`` (the default)
    An I-optimal design: each step adds the cell that most lowers
    ``trace(M^{-1} A)``, the mean variance of the fit's prediction over
    every valid cell, weighted by ``cos theta_i cos theta_o`` (``A = sum_c
    w_c q_c q_c^T``, estimated on every 16th valid cell).  It asks for the
    cells that pin down the table where it is seen, not only the
    coefficients.  ``M^{-1} x`` and ``A M^{-1} x`` of every candidate
    follow by rank-one (Sherman-Morrison) updates.
``"condition"``
    Nielsen, Jensen and Ramamoorthi's (2015) criterion: each step adds the
    cell that minimises the condition number of ``Q_S`` over the leading
    ``min(|S| + 1, components)`` components (their number grows with the
    cells up to ``components``).  Every candidate's new extreme
    eigenvalues of ``Q_S^T Q_S`` are the extreme roots of the secular
    equation of a rank-one update, found by bisection.
``"dopt"``
    A greedy D-optimal design: each step adds the cell that most raises
    ``log det M``, the one of largest ``x^T M^{-1} x``.

Which is best was measured with the ``pca`` fit on the eight tuning
materials held out of the prior (docs/prior.md), against the mean of three
draws of as many random cells.  At 20 cells ``"iopt"`` beat them by 1.2 dB
(on 7 of the 8 materials, over every cell and over the reference rig's
reach alike); ``"dopt"`` and ``"condition"`` lost to them by 0.6-2.6 dB:
both chase the cells where the materials differ most (large ``theta_d``,
towards grazing), where the components also explain least.  At 100 cells
``"iopt"`` and random cells are level (-0.4 dB over every cell, +0.3 on
the reachable ones).

Only the leading ``components`` of the prior enter the design (default
``min(count, k)``).  The candidates are the valid cells inside ``allowed``
(a rig's reach, e.g. ``RigModel.default().reachable_mask()``: this module
sits below the devices and takes the mask, not the rig), of which at most
``candidates`` (default :data:`DEFAULT_CANDIDATES` of the criterion) are
kept by a draw of ``seed``; the result is deterministic for a prior and a
seed::

    from gonio.reconstruction.optimal import optimal_cells

    cells = optimal_cells(prior, 20, allowed=rig.reachable_mask())   # 20 flat grid cells
    record, table = run_trial(reference, None, cells=cells, method="pca", prior=prior)
"""

from __future__ import annotations

import numpy as np

from ..errors import GonioError
from .grid import GRID_SHAPE
from .prior import _valid_flat, cosine_weights
from .prior_fit import PriorSettings

__all__ = ["CRITERIA", "DEFAULT_CANDIDATES", "OptimalDesignError", "design_condition", "design_log_det",
           "design_mean_variance", "optimal_cells"]

#: Candidate cells each criterion scans at most (a deterministic draw of the allowed valid cells): the
#: condition number's bisections cost about 50 times a rank-one step (100 cells in seconds either way).
DEFAULT_CANDIDATES = {"iopt": 20_000, "condition": 4_000, "dopt": 50_000}
#: The design criteria :func:`optimal_cells` knows, the default first.
CRITERIA = ("iopt", "condition", "dopt")
#: ``"iopt"`` estimates the weighted mean over the valid cells on every this-many-th of them.
_AVERAGE_STRIDE = 16
#: The ridge of the designs on the scaled components: the ``pca`` fit's.
DEFAULT_RIDGE = PriorSettings.ridge
#: Bisection steps of the secular equation (the ``"condition"`` criterion).
_BISECTIONS = 16


class OptimalDesignError(GonioError, ValueError):
    """An optimal design that cannot be made as asked (a bad count, mask or option)."""


def _candidates(allowed, limit, seed):
    """Flat grid cells of the candidates (sorted), their positions in the prior's valid cells, the allowed count."""
    flat = _valid_flat()
    if allowed is None:
        position = np.arange(flat.size)
    else:
        allowed = np.asarray(allowed)
        if allowed.shape != GRID_SHAPE or allowed.dtype != bool:
            raise OptimalDesignError(f"allowed mask has shape {allowed.shape} and dtype {allowed.dtype}; "
                                     f"expected a bool mask of shape {GRID_SHAPE}")
        position = np.flatnonzero(allowed.ravel()[flat])
    total = position.size
    if limit is not None and total > limit:
        rng = np.random.default_rng([int(seed), 13])
        position = np.sort(rng.choice(position, size=limit, replace=False))
    return flat[position], position, total


def _check_int(value, name, low, high, accepted):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise OptimalDesignError(f"{name} {value!r} is not {accepted}")
    return int(value)


def optimal_cells(prior, count, allowed=None, *, components=None, ridge=None, candidates=None, seed=0,
                  criterion="iopt") -> np.ndarray:
    """``count`` flat grid cells (int64, in the order chosen) that make the prior's fit well conditioned.

    Parameters
    ----------
    prior : :class:`~.prior.Prior`
    count : int >= 1
        Cells to choose; at most the allowed valid cells.
    allowed : bool array ``(90, 90, 180)``, optional
        Only cells inside it are chosen (default: every valid cell).
    components : int, optional
        Leading components of the prior in the design (default
        ``min(count, k)``; at most ``k``).
    ridge : float, optional
        ``eta`` on the scaled components (default :data:`DEFAULT_RIDGE`,
        the ``pca`` fit's); not used by ``"condition"``.
    candidates : int, optional
        Candidate cells scanned at most (default :data:`DEFAULT_CANDIDATES`).
    seed : int >= 0
        Seed of the draw of the candidates.
    criterion : {"iopt", "condition", "dopt"}
        The module docstring says what each optimises.

    Raises :class:`OptimalDesignError` (a ValueError) naming what is wrong.
    """
    if criterion not in CRITERIA:
        raise OptimalDesignError(f"criterion {criterion!r} is unknown; choose one of {', '.join(CRITERIA)}")
    seed = _check_int(seed, "seed", 0, 2 ** 63 - 1, "an integer >= 0")
    limit = DEFAULT_CANDIDATES[criterion]
    if candidates is not None:
        limit = _check_int(candidates, "candidates", 1, 10 ** 8, "an integer >= 1")
    eta = DEFAULT_RIDGE if ridge is None else ridge
    if isinstance(eta, bool) or not isinstance(eta, (int, float, np.floating)) or not (0 < eta <= 1e6):
        raise OptimalDesignError(f"ridge {ridge!r} is not a number > 0 (a variance on the scaled components)")
    cells, position, total = _candidates(allowed, limit, seed)
    count = _check_int(count, "count", 1, max(total, 1),
                       f"a number of cells in 1..{total:,} (the allowed valid cells)")
    k = prior.n_components
    kc = min(count, k) if components is None else _check_int(components, "components", 1, k,
                                                              f"an integer in 1..{k} (the prior's components)")
    if count > cells.size:
        raise OptimalDesignError(f"count {count} is more than the {cells.size:,} candidate cells scanned; "
                                 f"give candidates >= count")
    x = _scaled_rows(prior, position, kc)
    if criterion == "condition":
        chosen = _greedy_condition(x, count)
    else:
        chosen = _greedy_log_det(x, count, eta) if criterion == "dopt" else _greedy_average(
            x, count, eta, _weighted_second_moment(prior, kc))
    return cells[chosen].astype(np.int64)


def _scale(prior, kc):
    """The training standard deviations of the leading ``kc`` components: what scales them for the design."""
    return np.sqrt(np.asarray(prior.variances[:kc], dtype=np.float64))


def _scaled_rows(prior, position, kc):
    """``Q~`` ``(len(position), kc)`` float64, C order: the leading ``kc`` scaled components at valid ``position``."""
    return np.ascontiguousarray(prior.components[:kc, position].T * _scale(prior, kc), dtype=np.float64)


def _weighted_second_moment(prior, kc):
    """``A = sum_c w_c q~_c q~_c^T`` (``k x k``) of the leading ``kc`` scaled components over every 16th valid cell."""
    q = np.asarray(prior.components[:kc, ::_AVERAGE_STRIDE], dtype=np.float64) * _scale(prior, kc)[:, None]
    w = cosine_weights()[::_AVERAGE_STRIDE].astype(np.float64)
    return (q * w) @ q.T


def _greedy_log_det(x, count, eta):
    """Rows of ``x`` ``(n, k)`` chosen greedily to maximise ``log det(X_S^T X_S + eta I)``."""
    n, k = x.shape
    squares = np.einsum("ij,ij->i", x, x)
    inverse = np.eye(k) / eta
    gain = squares / eta  # x^T M^-1 x for every candidate
    chosen = np.empty(count, dtype=np.int64)
    for step in range(count):
        best = int(np.argmax(gain))
        chosen[step] = best
        u = inverse @ x[best]
        scale = 1.0 + float(x[best] @ u)
        inverse -= np.outer(u, u) / scale
        projection = x @ u
        gain -= projection * projection / scale
        gain[chosen[:step + 1]] = -np.inf
    return chosen


def _greedy_average(x, count, eta, target):
    """Rows of ``x`` chosen greedily to minimise ``trace(M^-1 A)``, ``M = X_S^T X_S + eta I`` (I-optimal)."""
    n, k = x.shape
    u = x / eta  # M^-1 x of every candidate
    v = u @ target  # A M^-1 x
    chosen = np.empty(count, dtype=np.int64)
    taken = np.zeros(n, dtype=bool)
    for step in range(count):
        gain = np.einsum("ij,ij->i", u, v) / (1.0 + np.einsum("ij,ij->i", x, u))
        gain[taken] = -np.inf
        best = int(np.argmax(gain))
        chosen[step], taken[best] = best, True
        ub, vb = u[best].copy(), v[best].copy()
        scale = 1.0 + float(x[best] @ ub)
        coupling = x @ ub
        u -= np.outer(coupling, ub) / scale
        v -= np.outer(coupling, vb) / scale
    return chosen


def _secular_root(lam, z2, low, high):
    """Per candidate, the root in ``(low, high)`` of ``1 + sum z2 / (lam - mu)`` (increasing in ``mu``)."""
    buffer = np.empty_like(z2)
    for _ in range(_BISECTIONS):
        mid = 0.5 * (low + high)
        np.subtract(lam[None, :], mid[:, None], out=buffer)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(z2, buffer, out=buffer)
        above = buffer.sum(axis=1) > -1.0
        high = np.where(above, mid, high)
        low = np.where(above, low, mid)
    return 0.5 * (low + high)


def _greedy_condition(x, count):
    """Rows of ``x`` ``(n, k)`` chosen greedily to minimise the condition number (Nielsen's criterion).

    At step ``s`` the design uses the leading ``c = min(s + 1, k)``
    columns; the new smallest and largest eigenvalues of ``X_S^T X_S + x
    x^T`` for every candidate ``x`` are the extreme roots of the secular
    equation in the eigenbasis of ``X_S^T X_S``.
    """
    n, k = x.shape
    chosen = np.empty(count, dtype=np.int64)
    taken = np.zeros(n, dtype=bool)
    for step in range(count):
        c = min(step + 1, k)
        rows = x[chosen[:step], :c]
        lam, vectors = np.linalg.eigh(rows.T @ rows)
        lam = np.maximum(lam, 0.0)
        z2 = (x[:, :c] @ vectors) ** 2
        norm = z2.sum(axis=1)
        if c == 1:
            score = np.zeros(n)  # one column: every cell is perfectly conditioned; take the strongest
            score -= norm
        else:
            smallest = _secular_root(lam, z2, np.full(n, lam[0]), np.minimum(lam[1], lam[0] + norm))
            largest = _secular_root(lam, z2, np.full(n, lam[-1]), lam[-1] + norm)
            with np.errstate(divide="ignore"):
                score = largest / smallest
            score[~np.isfinite(score)] = np.inf
        score[taken] = np.inf
        best = int(np.argmin(score))
        chosen[step] = best
        taken[best] = True
    return chosen


def design_log_det(prior, cells, components=None, ridge=DEFAULT_RIDGE):
    """``log det(Q~_S^T Q~_S + eta I)`` of flat ``cells`` over the leading scaled ``components`` (``"dopt"``)."""
    q = _rows(prior, cells, components)
    return float(np.linalg.slogdet(q.T @ q + ridge * np.eye(q.shape[1]))[1])


def design_mean_variance(prior, cells, components=None, ridge=DEFAULT_RIDGE):
    """``trace(M^-1 A)`` of flat ``cells`` (the ``"iopt"`` score, lower is better).

    The cosine-weighted mean over the valid cells of the ridge fit's
    prediction variance, for unit noise, up to a constant factor.
    """
    q = _rows(prior, cells, components)
    target = _weighted_second_moment(prior, q.shape[1])
    return float(np.trace(np.linalg.solve(q.T @ q + ridge * np.eye(q.shape[1]), target)))


def design_condition(prior, cells, components=None):
    """The condition number of ``Q~_S`` (flat ``cells`` x the leading scaled ``components``): Nielsen's score."""
    return float(np.linalg.cond(_rows(prior, cells, components)))


def _rows(prior, cells, components):
    from .prior import valid_position

    position = valid_position(cells)
    if np.any(position < 0):
        raise OptimalDesignError("a cell of the design lies below the horizon")
    kc = min(len(position), prior.n_components) if components is None else int(components)
    return _scaled_rows(prior, position, kc)
