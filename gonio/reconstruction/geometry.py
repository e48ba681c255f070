"""Rusinkiewicz half/difference coordinates, the validity mask and table lookups.

Directions are unit vectors in the local frame of the surface (normal +z),
stacked on the last axis (``(..., 3)``); angles are radians.  All functions
are vectorised over any leading shape.  The nearest lookup reproduces the
official MERL reader (``BRDFRead.cpp``) index for index, because the
evaluation protocol renders through it.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .grid import GRID_SHAPE, N_PHI_D, N_THETA_D, N_THETA_H, cell_angles


def _normalize(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def half_diff_from_io(wi, wo):
    """Half/difference angles of incoming and outgoing directions.

    Returns ``(theta_h, phi_h, theta_d, phi_d)``; ``phi_d`` is in ``(-pi, pi]``
    (fold it into ``[0, pi)`` with reciprocity, as :func:`cell_index` does).
    The difference vector is ``wi`` rotated by ``-phi_h`` about the normal and
    then by ``-theta_h`` about the binormal, as in the official reader.
    """
    wi = _normalize(wi)
    h = _normalize(wi + _normalize(wo))
    theta_h = np.arccos(np.clip(h[..., 2], -1.0, 1.0))
    phi_h = np.arctan2(h[..., 1], h[..., 0])
    cp, sp = np.cos(phi_h), np.sin(phi_h)
    x = wi[..., 0] * cp + wi[..., 1] * sp
    y = -wi[..., 0] * sp + wi[..., 1] * cp
    z = wi[..., 2]
    ct, st = np.cos(theta_h), np.sin(theta_h)
    dx = x * ct - z * st
    dz = x * st + z * ct
    theta_d = np.arccos(np.clip(dz, -1.0, 1.0))
    phi_d = np.arctan2(y, dx)
    return theta_h, phi_h, theta_d, phi_d


def half_diff_of_pair(wi, wo):
    """:func:`half_diff_from_io` of one pair of directions (3-sequences), in plain floats.

    The same formula step by step, for the per-reading paths (the simulator
    answering a ``MEAS``, the driver checking a pose), where numpy's cost per
    call on one element is fifty times the arithmetic.  Raises ValueError
    when the half vector is undefined (``wo = -wi``), where the array form
    gives NaN.
    """
    def unit(v):
        x, y, z = (float(c) for c in v)
        n = math.sqrt(x * x + y * y + z * z)
        if n == 0.0:
            raise ValueError("light and sensor directions opposite (or of length 0): the half vector is undefined")
        return x / n, y / n, z / n

    ix, iy, iz = unit(wi)
    ox, oy, oz = unit(wo)
    hx, hy, hz = unit((ix + ox, iy + oy, iz + oz))
    theta_h = math.acos(min(max(hz, -1.0), 1.0))
    phi_h = math.atan2(hy, hx)
    cp, sp = math.cos(phi_h), math.sin(phi_h)
    x = ix * cp + iy * sp
    y = -ix * sp + iy * cp
    ct, st = math.cos(theta_h), math.sin(theta_h)
    dx = x * ct - iz * st
    dz = x * st + iz * ct
    theta_d = math.acos(min(max(dz, -1.0), 1.0))
    phi_d = math.atan2(y, dx)
    return theta_h, phi_h, theta_d, phi_d


def io_from_half_diff(theta_h, phi_h, theta_d, phi_d):
    """Incoming and outgoing unit directions ``(wi, wo)`` of half/difference angles."""
    theta_h, phi_h, theta_d, phi_d = np.broadcast_arrays(
        *(np.asarray(a, dtype=float) for a in (theta_h, phi_h, theta_d, phi_d))
    )
    d = np.stack(
        [np.sin(theta_d) * np.cos(phi_d), np.sin(theta_d) * np.sin(phi_d), np.cos(theta_d)],
        axis=-1,
    )
    ct, st = np.cos(theta_h), np.sin(theta_h)
    x = d[..., 0] * ct + d[..., 2] * st
    z = -d[..., 0] * st + d[..., 2] * ct
    cp, sp = np.cos(phi_h), np.sin(phi_h)
    wi = np.stack([x * cp - d[..., 1] * sp, x * sp + d[..., 1] * cp, z], axis=-1)
    h = np.stack([st * cp, st * sp, ct], axis=-1)
    wo = 2.0 * np.sum(wi * h, axis=-1, keepdims=True) * h - wi
    return wi, wo


def cell_index(theta_h, theta_d, phi_d):
    """Grid indices ``(i, j, k)`` of angles, exactly as the official MERL reader.

    ``i = floor(sqrt(theta_h / (pi/2)) * 90)``, ``j = floor(theta_d / (pi/2) * 90)``,
    ``k = floor(phi_d / pi * 180)`` after ``phi_d < 0 -> phi_d + pi``; each
    clamped to the grid.
    """
    theta_h = np.maximum(np.asarray(theta_h, dtype=float), 0.0)
    i = np.floor(np.sqrt(theta_h / (np.pi / 2)) * N_THETA_H)
    j = np.floor(np.asarray(theta_d, dtype=float) / (np.pi / 2) * N_THETA_D)
    phi_d = np.asarray(phi_d, dtype=float)
    phi_d = np.where(phi_d < 0, phi_d + np.pi, phi_d)
    k = np.floor(phi_d / np.pi * N_PHI_D)
    return (
        np.clip(i, 0, N_THETA_H - 1).astype(np.intp),
        np.clip(j, 0, N_THETA_D - 1).astype(np.intp),
        np.clip(k, 0, N_PHI_D - 1).astype(np.intp),
    )


def cell_of_directions(wi, wo):
    """Flat grid index (C order over ``GRID_SHAPE``) of the cell the official reader picks."""
    theta_h, _, theta_d, phi_d = half_diff_from_io(wi, wo)
    return np.ravel_multi_index(cell_index(theta_h, theta_d, phi_d), GRID_SHAPE)


def incoming_cosine(flat_index=None):
    """``cos theta_i`` of cells at their grid angles (``phi_h = 0``), not clamped."""
    theta_h, theta_d, phi_d = cell_angles(flat_index)
    wi, _ = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
    return wi[..., 2]


def geometric_valid_mask():
    """Cells whose incoming and outgoing directions are both above the horizon.

    Evaluated at the cells' grid angles with ``phi_h = 0``, the same rule the
    measured MERL files and ``nbrdf_to_merl.py`` use to write -1; 76.2 % of
    the grid is valid.  A fresh copy each call: the mask (about a second to
    compute) is computed once per process, since a run needs it in the
    planner, the previews and the final reconstruction alike.
    """
    return _geometric_valid_mask().copy()


@lru_cache(maxsize=1)
def _geometric_valid_mask():
    theta_h, theta_d, phi_d = cell_angles()
    wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
    mask = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    mask.setflags(write=False)
    return mask


def distance_to_reach(reach):
    """Flat ``(N_CELLS,)`` read-only grid distances of every cell to the bool mask ``reach`` (0 inside it).

    Cached per mask: a run asks it of the same rig's reach at every table, and the final table's
    reconstruction (:mod:`.edge_trend`) and error estimate both ask it.
    """
    return _distance_to_reach(np.ascontiguousarray(reach, dtype=bool).tobytes())


@lru_cache(maxsize=4)
def _distance_to_reach(reach_bytes):
    from scipy.ndimage import distance_transform_edt

    reach = np.frombuffer(reach_bytes, dtype=bool).reshape(GRID_SHAPE)
    distance = distance_transform_edt(~reach).reshape(-1) if reach.any() else np.zeros(reach.size)
    distance.setflags(write=False)
    return distance


def valid_mask(table):
    """Cells of a table whose three channel values are all >= 0 (measured)."""
    return np.all(np.asarray(table) >= 0, axis=-1)


def lookup_nearest(table, wi, wo):
    """Reflectance ``(..., 3)`` at directions by the official reader's nearest cell.

    Missing cells come back negative, as stored; callers that render treat
    them as 0.
    """
    flat = cell_of_directions(wi, wo)
    return np.asarray(table).reshape(-1, table.shape[-1])[flat]


def lookup_trilinear(table, wi, wo):
    """Reflectance ``(..., 3)`` at directions, interpolated between the 8 nearest cells.

    Continuous index coordinates follow the grid's own warping (``sqrt`` in
    ``theta_h``); ``phi_d`` wraps around (index 180 is index 0 by
    reciprocity) while the elevations clamp at the ends.  Missing neighbours
    are left out and the remaining weights renormalised, so a lookup next to
    the horizon still gives a measured value; where all eight are missing
    the result is -1.
    """
    table = np.asarray(table)
    theta_h, _, theta_d, phi_d = half_diff_from_io(wi, wo)
    phi_d = np.where(phi_d < 0, phi_d + np.pi, phi_d)
    coords = (
        np.clip(np.sqrt(np.maximum(theta_h, 0) / (np.pi / 2)) * N_THETA_H, 0, N_THETA_H - 1),
        np.clip(theta_d / (np.pi / 2) * N_THETA_D, 0, N_THETA_D - 1),
        np.mod(phi_d / np.pi * N_PHI_D, N_PHI_D),
    )
    lower = [np.floor(c).astype(np.intp) for c in coords]
    frac = [c - lo for c, lo in zip(coords, lower)]
    sizes = (N_THETA_H, N_THETA_D, N_PHI_D)
    total = np.zeros(np.shape(theta_h) + table.shape[-1:])
    weight_sum = np.zeros(np.shape(theta_h) + (1,))
    for corner in np.ndindex(2, 2, 2):
        idx = []
        w = np.ones(np.shape(theta_h))
        for axis, bit in enumerate(corner):
            n = lower[axis] + bit
            n = np.mod(n, sizes[axis]) if axis == 2 else np.minimum(n, sizes[axis] - 1)
            idx.append(n)
            w = w * (frac[axis] if bit else 1.0 - frac[axis])
        values = table[idx[0], idx[1], idx[2]]
        ok = np.all(values >= 0, axis=-1, keepdims=True)
        w = w[..., None] * ok
        total += w * np.where(ok, values, 0.0)
        weight_sum += w
    with np.errstate(invalid="ignore", divide="ignore"):
        out = total / weight_sum
    return np.where(weight_sum > 0, out, -1.0)
