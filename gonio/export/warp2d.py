"""Mitsuba's continuous marginal 2D warp, in numpy: the map a ``.bsdf`` file's tables live on.

A ``.bsdf`` file (Dupuy & Jakob 2018) stores its reflectance not on the
directions themselves but on a *warped* unit square: the visible-normal
distribution is turned into a bijection of ``[0, 1]^2`` (Mitsuba's
``Marginal2D<Float, N, Continuous=true>``), and the RGB values are sampled at
regular points of the square's *preimage*, so that they crowd where the
microfacet distribution is large.  To write such a file we need the forward
map (:meth:`MarginalWarp.sample`, square to half-vector coordinates), and to
read one back without Mitsuba the inverse (:meth:`MarginalWarp.invert`),
both exactly as the plugin computes them, including its linear interpolation
between the tabulated slices of the conditioning parameters (``phi_i``,
``theta_i``).  This is our own numpy code following the published algorithm:
a density given at the nodes of a regular grid, interpolated bilinearly; the
marginal over rows and the conditional along each row are piecewise
quadratic CDFs inverted in closed form.

Slices and their interpolation are given as a list of ``(slice_index,
weight)`` pairs of arrays (:func:`slice_weights`), so one call serves many
points with different parameters.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MarginalWarp", "slice_weights", "eval_bilinear"]

_EPSILON = float(np.finfo(np.float32).epsneg) / 2  # Dr.Jit's Epsilon<float>, 2**-24
_ONE_MINUS_EPSILON = 1.0 - _EPSILON


def slice_weights(param_values, params):
    """Slices and linear weights of points with parameters ``params``, as Mitsuba interpolates them.

    Parameters
    ----------
    param_values : sequence of 1-D arrays
        The tabulated values of each parameter (outermost first, like the
        tensor's leading axes).
    params : sequence of arrays
        Each point's value of each parameter (same shape for all).

    Returns
    -------
    list of (ndarray of intp, ndarray)
        Flat slice indices (C order over the parameter axes) and weights;
        the weights of a point sum to 1.  A parameter tabulated at one value
        is ignored (weight 1), as in Mitsuba.
    """
    sizes = [len(v) for v in param_values]
    strides, running = [0] * len(sizes), 1
    for d in range(len(sizes) - 1, -1, -1):
        strides[d] = running if sizes[d] > 1 else 0
        running *= sizes[d]
    shape = np.shape(params[0]) if params else ()
    pairs = [(np.zeros(shape, dtype=np.intp), np.ones(shape))]
    for d, values in enumerate(param_values):
        values = np.asarray(values, dtype=float)
        if len(values) == 1:
            continue
        p = np.asarray(params[d], dtype=float)
        # Mitsuba's find_interval with the predicate values[i] < p: the last node strictly below p.
        index = np.clip(np.searchsorted(values, p, side="left") - 1, 0, len(values) - 2)
        p0, p1 = values[index], values[index + 1]
        w1 = np.clip((p - p0) / (p1 - p0), 0.0, 1.0)
        pairs = [
            pair
            for s, w in pairs
            for pair in ((s + strides[d] * index, w * (1.0 - w1)), (s + strides[d] * (index + 1), w * w1))
        ]
    return pairs


def _blend(array, pairs, *index):
    """``sum_k w_k * array[slice_k, *index]``: the slice-interpolated gather Mitsuba's lookup does."""
    total = None
    for s, w in pairs:
        value = array[(s, *index)]
        value = value * w.reshape(w.shape + (1,) * (value.ndim - w.ndim))
        total = value if total is None else total + value
    return total


def eval_bilinear(grid, pos, pairs):
    """Bilinear interpolation of node values ``grid`` (slices, ..., h, w) at ``pos`` (..., 2) in [0, 1]^2.

    ``pos[..., 0]`` runs along the last axis (width), ``pos[..., 1]`` along
    the one before, as Mitsuba's ``Marginal2D.eval``; extra axes between the
    slice axis and the grid (channels) come out last.
    """
    h, w = grid.shape[-2:]
    x = np.clip(pos[..., 0], 0.0, 1.0) * (w - 1)
    y = np.clip(pos[..., 1], 0.0, 1.0) * (h - 1)
    px = np.minimum(x.astype(np.intp), w - 2)
    py = np.minimum(y.astype(np.intp), h - 2)
    fx = (x - px)
    fy = (y - py)
    flat = np.moveaxis(grid, (-2, -1), (1, 2))  # slices, h, w, ...
    extra = (slice(None),) * (grid.ndim - 3)

    def corner(dy, dx):
        return _blend(flat, pairs, py + dy, px + dx, *extra)

    fx = fx.reshape(fx.shape + (1,) * len(extra))
    fy = fy.reshape(fy.shape + (1,) * len(extra))
    top = corner(0, 0) * (1 - fx) + corner(0, 1) * fx
    bottom = corner(1, 0) * (1 - fx) + corner(1, 1) * fx
    return top * (1 - fy) + bottom * fy


def _sample_segment(sample, inv_width, v0, v1):
    """Position in [0, 1] within a patch where a linear density v0..v1 accumulates ``sample``."""
    non_const = np.abs(v0 - v1) > 1e-4 * (v0 + v1)
    divisor = np.where(non_const, v0 - v1, v0 + v1)
    s = sample * 2.0 * inv_width
    s = np.where(non_const, v0 - np.sqrt(np.maximum(v0 * v0 + s * (v1 - v0), 0.0)), s)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(divisor != 0.0, s / np.where(divisor != 0.0, divisor, 1.0), s)


def _invert_segment(fraction, width, v0, v1):
    """Inverse of :func:`_sample_segment`: mass of a linear density v0..v1 up to ``fraction``."""
    return fraction * (v0 + (v1 - v0) * 0.5 * fraction) * width


class MarginalWarp:
    """Continuous marginal warp of densities on a node grid, one per slice of the parameters.

    Parameters
    ----------
    data : array_like, shape (slices, h, w)
        Non-negative density at the grid nodes of each slice; axis ``h``
        is the square's y, axis ``w`` its x.
    normalize : bool
        Scale each slice to integrate to 1 over the square (Mitsuba's
        default, and what the ``measured`` plugin uses for ``vndf``).
    """

    def __init__(self, data, normalize: bool = True):
        data = np.asarray(data, dtype=float)
        if data.ndim != 3 or data.shape[1] < 2 or data.shape[2] < 2:
            raise ValueError(f"warp data must be (slices, h >= 2, w >= 2), got shape {data.shape}")
        self.h, self.w = data.shape[1:]
        scale_x, scale_y = 0.5 / (self.w - 1), 0.5 / (self.h - 1)
        cond = np.cumsum(scale_x * (data[:, :, :-1] + data[:, :, 1:]), axis=2)
        rows = cond[:, :, -1]
        marg = np.cumsum(scale_y * (rows[:, :-1] + rows[:, 1:]), axis=1)
        if normalize:
            total = marg[:, -1]
            if np.any(total <= 0) or not np.all(np.isfinite(total)):
                raise ValueError("warp data must have a positive, finite integral in every slice")
            norm = 1.0 / total
            cond = cond * norm[:, None, None]
            marg = marg * norm[:, None]
            data = data * norm[:, None, None]
        self.data, self.cond, self.marg = data, cond, marg

    def _cond_before(self, pairs, row, col, fy):
        """Conditional CDF up to column ``col`` (exclusive), interpolated between rows at ``fy``; 0 at col 0."""
        c = np.maximum(col - 1, 0)
        value = _blend(self.cond, pairs, row, c) * (1 - fy) + _blend(self.cond, pairs, row + 1, c) * fy
        return np.where(col > 0, value, 0.0)

    def sample(self, u, pairs):
        """Forward map: points ``u`` (..., 2) of the unit square to warped points (..., 2)."""
        u = np.clip(np.asarray(u, dtype=float), _EPSILON, _ONE_MINUS_EPSILON)
        sx, sy = u[..., 0], u[..., 1]
        h, w = self.h, self.w
        # Row: the marginal CDF, interpolated between slices, searched node by node.
        marg = np.stack([_blend(self.marg, pairs, np.full(sy.shape, r)) for r in range(h - 1)], axis=-1)
        row = np.minimum(np.sum(marg < sy[..., None], axis=-1), h - 2)
        before = np.take_along_axis(marg, np.maximum(row - 1, 0)[..., None], axis=-1)[..., 0]
        sy = sy - np.where(row > 0, before, 0.0)
        r0 = _blend(self.cond, pairs, row, w - 2)
        r1 = _blend(self.cond, pairs, row + 1, w - 2)
        fy = _sample_segment(sy, h - 1, r0, r1)
        sx = sx * (r0 + (r1 - r0) * fy)
        # Column: the conditional CDF of the two rows, interpolated at fy.
        cond = np.stack(
            [_blend(self.cond, pairs, row, np.full(sx.shape, c)) * (1 - fy)
             + _blend(self.cond, pairs, row + 1, np.full(sx.shape, c)) * fy for c in range(w - 1)],
            axis=-1,
        )
        col = np.minimum(np.sum(cond < sx[..., None], axis=-1), w - 2)
        sx = sx - self._cond_before(pairs, row, col, fy)
        c0 = _blend(self.data, pairs, row, col) * (1 - fy) + _blend(self.data, pairs, row + 1, col) * fy
        c1 = _blend(self.data, pairs, row, col + 1) * (1 - fy) + _blend(self.data, pairs, row + 1, col + 1) * fy
        fx = _sample_segment(sx, w - 1, c0, c1)
        return np.stack([(col + fx) / (w - 1), (row + fy) / (h - 1)], axis=-1)

    def invert(self, v, pairs):
        """Inverse map: warped points ``v`` (..., 2) back to the unit square (..., 2)."""
        v = np.clip(np.asarray(v, dtype=float), 0.0, 1.0)
        h, w = self.h, self.w
        x, y = v[..., 0] * (w - 1), v[..., 1] * (h - 1)
        px = np.minimum(x.astype(np.intp), w - 2)
        py = np.minimum(y.astype(np.intp), h - 2)
        fx, fy = x - px, y - py
        c0 = _blend(self.data, pairs, py, px) * (1 - fy) + _blend(self.data, pairs, py + 1, px) * fy
        c1 = _blend(self.data, pairs, py, px + 1) * (1 - fy) + _blend(self.data, pairs, py + 1, px + 1) * fy
        sx = _invert_segment(fx, 1.0 / (w - 1), c0, c1) + self._cond_before(pairs, py, px, fy)
        r0 = _blend(self.cond, pairs, py, w - 2)
        r1 = _blend(self.cond, pairs, py + 1, w - 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = sx / (r0 + (r1 - r0) * fy)
        before = _blend(self.marg, pairs, np.maximum(py - 1, 0))
        sy = _invert_segment(fy, 1.0 / (h - 1), r0, r1) + np.where(py > 0, before, 0.0)
        return np.stack([sx, sy], axis=-1)
