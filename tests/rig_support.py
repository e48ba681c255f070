"""Helpers of the rig model tests (rig file, kinematics, motion, reach): grid cells and a sample of poses."""

from __future__ import annotations

import math

import numpy as np

from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.grid import GRID_SHAPE

DEG = math.pi / 180


def flat(i, j, k):
    """Flat index of grid cell ``(i, j, k)``."""
    return int(np.ravel_multi_index((i, j, k), GRID_SHAPE))


def pose_sample(rig, n=3000, seed=11):
    """Poses ``(m, 4)`` where the one-pose (plain-float) paths must agree with the array forms.

    Planned poses of ``n`` random valid cells, ``n`` wild poses (out of
    range, below the horizon, any azimuth) and the degenerate points: arms at
    the normal, on each other, opposite, on every limit.
    """
    rng = np.random.default_rng(seed)
    cells = rng.choice(np.flatnonzero(geometric_valid_mask()), n, replace=False)
    poses, reachable = rig.poses_for_cells(cells)
    wild = np.column_stack([rng.uniform(-3.4, 3.4, n), rng.uniform(-0.1, 1.5, n),
                            rng.uniform(-3.0, 3.0, n), rng.uniform(-0.1, 1.5, n)])
    special = np.radians([[0, 0, 0, 0], [30, 0, 120, 0], [10, 40, 10, 40], [0, 40, 180, 40],
                          [0, 80, 150, 80], [0, 30, 3, 30], [-180, 45, 150, 10]])
    return np.vstack([poses[reachable], wild, special])
