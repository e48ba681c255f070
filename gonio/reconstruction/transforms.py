"""The log mapping and DCT bases both reconstructors share.

BRDF values span five decades (a diffuse floor next to a mirror-like
peak), so both methods work on ``log(rho + eps)``: in that domain the table
is smooth and its DCT coefficients decay fast, which is what makes sparse
recovery work.  ``eps`` keeps zeros finite and stops the darkest cells, which
renders barely show, from dominating the fit; it is a fixed fraction of each
channel's median measured value, so it scales with the material.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.fft

#: eps of the log mapping, as a fraction of each channel's median measured value.
LOG_OFFSET_FRACTION = 0.01


def log_offsets(values):
    """Per-channel ``eps`` for measured ``values`` of shape ``(m, 3)``."""
    values = np.asarray(values, dtype=float)
    median = np.median(np.maximum(values, 0.0), axis=0)
    floor = np.maximum(np.abs(values).max(axis=0), 1e-300) * 1e-9
    return np.maximum(LOG_OFFSET_FRACTION * median, floor)


def to_log(values, eps):
    """``log(max(rho, 0) + eps)``: the domain the reconstructors work in."""
    return np.log(np.maximum(values, 0.0) + eps)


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
