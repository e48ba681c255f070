"""The MERL half/difference grid: its shape, its channel scales and the angle of every cell.

Everything inside gonio holds an isotropic BRDF as an array of shape
``(90, 90, 180, 3)`` indexed ``(theta_h, theta_d, phi_d, channel)`` in
reflectance units (1/sr), with missing cells negative.  The grid is warped in
``theta_h`` (``theta_h = (i / 90)**2 * pi/2``) so that the narrow specular
peak near ``theta_h = 0`` gets many cells; ``theta_d`` and ``phi_d`` are
uniform.  ``phi_d`` covers ``[0, pi)`` only: reciprocity makes
``phi_d + pi`` the same cell.
"""

from __future__ import annotations

import numpy as np

N_THETA_H = 90
N_THETA_D = 90
N_PHI_D = 180
GRID_SHAPE = (N_THETA_H, N_THETA_D, N_PHI_D)
TABLE_SHAPE = GRID_SHAPE + (3,)
N_CELLS = N_THETA_H * N_THETA_D * N_PHI_D

#: Reflectance per stored unit, per channel (red, green, blue), as in MERL's reader.
CHANNEL_SCALE = np.array([1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0])


def theta_h_of_index(i):
    """Half-vector elevation (radians) of theta_h index ``i`` (array or scalar)."""
    return (np.asarray(i, dtype=float) / N_THETA_H) ** 2 * (np.pi / 2)


def theta_d_of_index(j):
    """Difference elevation (radians) of theta_d index ``j``."""
    return np.asarray(j, dtype=float) / N_THETA_D * (np.pi / 2)


def phi_d_of_index(k):
    """Difference azimuth (radians) of phi_d index ``k``."""
    return np.asarray(k, dtype=float) / N_PHI_D * np.pi


def cell_angles(flat_index=None):
    """Angles ``(theta_h, theta_d, phi_d)`` of cells.

    With no argument, three arrays of ``GRID_SHAPE`` for the whole grid; with
    flat indices (C order over ``GRID_SHAPE``), three arrays of their shape.
    These are the angles the MERL files are sampled at (the lower corner of
    each cell in the official reader's nearest lookup).
    """
    if flat_index is None:
        i, j, k = np.indices(GRID_SHAPE, sparse=True)
    else:
        i, j, k = np.unravel_index(np.asarray(flat_index), GRID_SHAPE)
    return theta_h_of_index(i), theta_d_of_index(j), phi_d_of_index(k)
