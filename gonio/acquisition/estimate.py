"""How long a run takes: the move time along a list of poses, the time per reading, the full-grid comparison.

A run's estimated duration is the sum of the move times
(:meth:`gonio.devices.rig_model.RigModel.move_times`) from the home pose
(the rig's ``home_pose_deg``, where it parks after ``HOME``) through every
entry, plus a fixed overhead per reading: ``exposure_ms + readout_ms``
(:data:`READOUT_MS`, the sensor's readout and the serial round trips of
``MEAS``).  Homing, calibration and retries are not included.  A plan
with the automatic exposure counts its budget per entry instead
(:func:`gonio.acquisition.exposure.auto_budget_ms`), which the run keeps.

Examples
--------
>>> from gonio.devices.rig_model import RigModel
>>> rig = RigModel.default()
>>> format_duration(full_grid_seconds(rig))     # every reachable valid cell, serpentine order
'3 d 14 h'
>>> seconds_per_reading(DEFAULT_EXPOSURE_MS, READOUT_MS)
0.06
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..devices.rig_model import RigModel
from ..reconstruction.geometry import geometric_valid_mask
from ..reconstruction.grid import GRID_SHAPE

__all__ = [
    "DEFAULT_EXPOSURE_MS",
    "READOUT_MS",
    "format_duration",
    "full_grid_seconds",
    "home_radians",
    "move_seconds",
    "seconds_per_reading",
]

#: Exposure of each reading (ms) unless a plan says otherwise.
DEFAULT_EXPOSURE_MS = 10.0

#: Milliseconds per reading besides the exposure: sensor readout plus the
#: serial round trips of ``MEAS`` and the status polls around it (the
#: reference rig's sensor reads out in about 30 ms; two 115200-baud round
#: trips and polling take about 20 ms more).
READOUT_MS = 50.0


def format_duration(seconds) -> str:
    """Seconds as a person reads a duration: ``"42 s"``, ``"12 min"``, ``"7 h 12 min"``, ``"3 d 4 h"``."""
    s = float(seconds)
    if not math.isfinite(s):
        return "unknown"
    if s < 60:
        return f"{s:.0f} s"
    minutes = int(round(s / 60))
    if minutes < 60:
        return f"{minutes} min"
    hours, minutes = divmod(minutes, 60)
    if hours < 48:
        return f"{hours} h {minutes} min"
    hours = int(round(s / 3600))
    days, hours = divmod(hours, 24)
    return f"{days} d {hours} h"


def home_radians(home_pose_deg):
    """The home pose (degrees) as the ``(4,)`` radians an estimate starts from."""
    return np.radians(np.asarray(home_pose_deg, dtype=float))


def move_seconds(rig, poses, home):
    """Total move time from ``home`` through ``poses`` ``(n, 4)`` (radians), in order."""
    if len(poses) == 0:
        return 0.0
    path = np.vstack([home[None, :], poses])
    return float(rig.move_times(path[:-1], path[1:]).sum())


def seconds_per_reading(exposure_ms, readout_ms):
    """Seconds per reading besides the move: ``(exposure_ms + readout_ms) / 1000``."""
    return (float(exposure_ms) + float(readout_ms)) / 1000.0


@lru_cache(maxsize=4)
def _full_grid(rig, home_pose_deg):
    """``(reachable cells, move seconds)`` of measuring every reachable valid cell in serpentine order."""
    flat = np.flatnonzero(geometric_valid_mask().ravel())
    i, j, k = np.unravel_index(flat, GRID_SHAPE)
    # Serpentine: theta_d runs back and forth within theta_h, phi_d within each (theta_h, theta_d) row.
    k_sweep = np.where((i * GRID_SHAPE[1] + j) % 2 == 1, -k, k)
    j_sweep = np.where(i % 2 == 1, -j, j)
    flat = flat[np.lexsort((k_sweep, j_sweep, i))]
    poses, reachable = rig.poses_for_cells(flat)  # vectorised: the first reachable phi_h of each cell
    poses = poses[reachable]
    return int(reachable.sum()), move_seconds(rig, poses, home_radians(home_pose_deg))


def full_grid_seconds(rig=None, exposure_ms=DEFAULT_EXPOSURE_MS, readout_ms=READOUT_MS,
                      home_pose_deg=None):
    """Estimated seconds to measure every valid cell the rig can reach, for comparison with a plan.

    Serpentine order over the grid (``theta_h`` slowest, ``theta_d`` and
    ``phi_d`` sweeping back and forth), each cell at its first reachable
    phi_h (vectorised, about 1 s; cached per rig), moves from the home pose
    plus ``exposure_ms + readout_ms`` per reading.
    """
    rig = RigModel.default() if rig is None else rig
    home_pose_deg = rig.home_pose_deg if home_pose_deg is None else home_pose_deg
    n, moves = _full_grid(rig, tuple(float(a) for a in home_pose_deg))
    return moves + n * seconds_per_reading(exposure_ms, readout_ms)
