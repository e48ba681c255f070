"""The log mapping and the DCT bases both reconstructors share.

Both methods work on ``log(rho + eps)``, where a BRDF is smooth and its DCT
coefficients decay fast.  :func:`log_offsets` picks ``eps`` per channel from
the measured values: the plain rule (``robust=False``, the seed's ``paper``
method: :data:`LOG_OFFSET_FRACTION` of the median) or, for ``fast``, that
raised to a floor of :data:`LOW_PERCENTILE_FRACTION` of the
:data:`LOW_PERCENTILE`-th percentile of the positive readings, so a few
exact zeros do not dig holes in the log domain.  :func:`to_log` and
:func:`from_log` map between the domains (a noisy reading below zero keeps
its sign down to :data:`NEGATIVE_FLOOR` of ``-eps``); :func:`dct_matrix` and
:func:`inverse_dct_basis` are the orthonormal DCT-II bases of the block
solver.  Why the floor, and how its constants were chosen:
docs/reconstruction.md.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.fft

#: eps of the log mapping, as a fraction of each channel's median measured value.
LOG_OFFSET_FRACTION = 0.01
#: ``fast``'s lower bound on eps: this fraction of this percentile of the
#: channel's positive readings.
LOW_PERCENTILE = 5.0
LOW_PERCENTILE_FRACTION = 0.5
#: A reading below zero (a dark cell's noise, after dark subtraction) enters the log domain as itself
#: down to this fraction of ``-eps``, not clipped at 0: clipping would average a noise-only cell to about
#: 0.4 of its noise above the truth.  On a near-mirror through the simulator (half the readings of its
#: dark half below zero) 0.5 took the table from 38.95 to 40.47 dB and 0.9 to 40.57; readings that are
#: never negative (every exact table) map as before.
NEGATIVE_FLOOR = 0.5


def log_offsets(values, robust=True):
    """Per-channel ``eps`` for measured ``values`` of shape ``(m, 3)``.

    ``robust=False`` is the plain rule (``paper``); the default adds the
    percentile floor that keeps a few zeros from digging holes (``fast``).
    """
    values = np.asarray(values, dtype=float)
    median = np.median(np.maximum(values, 0.0), axis=0)
    floor = np.maximum(np.abs(values).max(axis=0), 1e-300) * 1e-9
    eps = np.maximum(LOG_OFFSET_FRACTION * median, floor)
    if robust:
        for c, channel in enumerate(values.T):
            positive = channel[channel > 0]
            if positive.size:
                eps[c] = max(eps[c], LOW_PERCENTILE_FRACTION * np.percentile(positive, LOW_PERCENTILE))
    return eps


def floored(values, eps):
    """``max(rho, -NEGATIVE_FLOOR * eps)``: the readings as the log domain takes them (:data:`NEGATIVE_FLOOR`)."""
    return np.maximum(values, -NEGATIVE_FLOOR * np.asarray(eps))


def to_log(values, eps):
    """``log(max(rho, -NEGATIVE_FLOOR * eps) + eps)``: the domain the reconstructors work in."""
    return np.log(floored(values, eps) + eps)


def from_log(logs, eps):
    """Inverse of :func:`to_log`, clipped at 0 (reflectance is never negative)."""
    return np.maximum(np.exp(logs) - eps, 0.0)


@lru_cache(maxsize=16)
def dct_matrix(n):
    """Orthonormal DCT-II matrix ``D`` (``D @ x == scipy.fft.dct(x, norm='ortho')``)."""
    d = scipy.fft.dct(np.eye(n), norm="ortho", axis=0)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=16)
def inverse_dct_basis(shape):
    """Columns: the 3-D DCT basis functions of a block, flattened in C order.

    ``basis @ coefficients`` is the block; row ``r`` is the basis evaluated
    at cell ``r`` of the block, so the rows of sampled cells form the
    sensing matrix of that block.
    """
    a, b, c = (dct_matrix(n).T for n in shape)
    basis = np.kron(np.kron(a, b), c)
    basis.setflags(write=False)
    return basis
