"""Readings as a reconstruction takes them: each cell once, repeated readings combined.

A run may read a cell more than once (a re-measure, an overlapping plan);
:func:`~gonio.reconstruction.reconstruct.reconstruct` takes each cell once.
:func:`combine_readings` merges the repeats::

    cells, values, sigma = combine_readings(cells, values, sigma)
    table = reconstruct(cells, values, sigma=sigma)

With standard deviations the repeats of a cell are combined by inverse
variance per channel (``sum(v / s^2) / sum(1 / s^2)``, standard deviation
``1 / sqrt(sum(1 / s^2))``); an exact reading (``sigma`` 0) among them wins
(several exact ones are averaged) and a reading of unknown uncertainty
(``sigma`` NaN) counts as exact, as
:func:`~gonio.reconstruction.reconstruct.reconstruct` treats it.  Without
``sigma`` the repeats are averaged plainly and ``None`` comes back.  Rows
with a non-finite value are dropped; the cells come back sorted.
"""

from __future__ import annotations

import numpy as np

__all__ = ["combine_readings"]


def combine_readings(cells, values, sigma=None):
    """``(cells, values, sigma)`` with each cell once (module docstring).

    Parameters
    ----------
    cells : int array ``(n,)``
    values : float array ``(n, 3)``
    sigma : float array ``(n, 3)``, optional
        Standard deviations of ``values``; 0 or NaN: exact.

    Returns
    -------
    cells : int64 array ``(m,)``, sorted, unique
    values : float array ``(m, 3)``
    sigma : float array ``(m, 3)`` (0 where exact) or None when none was given
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype=float).reshape(-1, 3)
    if values.shape[0] != cells.size:
        raise ValueError(f"{cells.size} cells but {values.shape[0]} rows of values")
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=float).reshape(-1, 3)
        if sigma.shape != values.shape:
            raise ValueError(f"sigma has shape {sigma.shape}, expected {values.shape}")
        if np.any(sigma < 0) or np.any(np.isinf(sigma)):
            raise ValueError("sigma must be finite and >= 0 (or NaN for an unknown uncertainty)")
    keep = np.isfinite(values).all(axis=1)
    cells, values = cells[keep], values[keep]
    unique, inverse, counts = np.unique(cells, return_inverse=True, return_counts=True)
    if sigma is None:
        if unique.size == cells.size:
            order = np.argsort(cells, kind="stable")
            return cells[order], values[order], None
        sums = np.zeros((unique.size, 3))
        np.add.at(sums, inverse, values)
        return unique, sums / counts[:, None], None
    sigma = sigma[keep]
    exact = ~(sigma > 0)                                # 0 or NaN: exact
    if unique.size == cells.size:
        order = np.argsort(cells, kind="stable")
        return cells[order], values[order], np.where(exact, 0.0, sigma)[order]
    # Exact readings of a cell outweigh every noisy one: combine those alone where a cell has any.
    exact_count = np.zeros((unique.size, 3))
    np.add.at(exact_count, inverse, exact.astype(float))
    exact_sum = np.zeros((unique.size, 3))
    np.add.at(exact_sum, inverse, np.where(exact, values, 0.0))
    weight = np.where(exact, 0.0, 1.0 / np.where(exact, 1.0, sigma) ** 2)
    weight_sum = np.zeros((unique.size, 3))
    np.add.at(weight_sum, inverse, weight)
    weighted = np.zeros((unique.size, 3))
    np.add.at(weighted, inverse, weight * values)
    has_exact = exact_count > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(has_exact, exact_sum / np.maximum(exact_count, 1), weighted / weight_sum)
        out_sigma = np.where(has_exact, 0.0, 1.0 / np.sqrt(weight_sum))
    return unique, out, out_sigma
