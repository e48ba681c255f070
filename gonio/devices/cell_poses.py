"""Which pose measures each grid cell: the planner's choice of the free half-vector azimuth phi_h.

An isotropic BRDF does not depend on the half-vector azimuth phi_h, so a
grid cell can be measured at any of the rig's phi_h candidates
(:func:`gonio.devices.reach.candidates`) whose pose the rig reaches.  This
module picks one per cell: without a previous pose the first reachable
(smallest phi_h, deterministic and independent of the other cells); with
one, the candidate of the quickest move from it (:mod:`gonio.devices.motion`),
ties going to the least azimuth travel; and along a sequence of cells
(``chain=True``) each from the one chosen before it, the greedy choice that
keeps a run's travel short.

``rig`` is a :class:`gonio.devices.rig_model.RigModel`; use its methods
:meth:`~gonio.devices.rig_model.RigModel.poses_for_cells` and
:meth:`~gonio.devices.rig_model.RigModel.pose_for_cell`, which call these.

Examples
--------
>>> from gonio.devices.rig_model import RigModel
>>> rig = RigModel.default()
>>> poses, reachable = rig.poses_for_cells([653_450, 0], previous=rig.home_pose, chain=True)
>>> reachable.tolist()  # cell 0 (theta_d = 0) has the arms on each other: blocked
[True, False]
"""

from __future__ import annotations

import numpy as np

from .base import Pose
from .kinematics import pose_array
from .motion import trapezoid_time, trapezoid_time_scalar
from .reach import CHUNK, candidates, cell_indices, first_candidates

__all__ = ["pose_for_cell", "poses_for_cells"]

_TIE_TIME = 1e-9  # seconds: move times closer than this are a tie


def _candidate_times(rig, c, prev):
    """Move time ``(n, m)`` of every candidate (without the settle time) from ``prev`` ``(n, 4)``."""
    speeds, accels = rig.speeds, rig.accels
    t = np.maximum(trapezoid_time(c["la"] - prev[:, 0:1], speeds[0], accels[0]),
                   trapezoid_time(c["sa"] - prev[:, 2:3], speeds[2], accels[2]))
    t_elev = np.maximum(trapezoid_time(c["le"] - prev[:, 1], speeds[1], accels[1]),
                        trapezoid_time(c["se"] - prev[:, 3], speeds[3], accels[3]))
    return np.maximum(t, t_elev[:, None])


def _quickest(times, travel):
    """Index (along the last axis) of the shortest time; ties go to the least azimuth travel, then the first.

    Where the elevation axes are the slowest, many phi_h candidates take the
    same time; of those the one turning the azimuths least is kept, which
    spares the arms (and the sensor's cable) a pointless swing and leaves
    them near the next cells of a run.
    """
    tied = times <= np.min(times, axis=-1, keepdims=True) + _TIE_TIME
    return np.argmin(np.where(tied, travel, np.inf), axis=-1)


def poses_for_cells(rig, flat_indices, previous=None, chain=False):
    """Poses measuring grid cells, vectorised; what a plan uses.

    Parameters
    ----------
    rig : RigModel
    flat_indices : array_like of int
        Flat indices (C order over ``GRID_SHAPE``) of the cells, any
        order; flattened.
    previous : Pose, array ``(4,)`` or ``(n, 4)``, optional
        Where the arms come from.  Without it each cell takes the
        smallest phi_h that the rig can reach (deterministic and
        independent of the other cells); with it, the phi_h of the
        shortest move from ``previous`` (ties, common where an elevation
        axis is the slowest: the least azimuth travel, then the smallest
        phi_h).  An
        ``(n, 4)`` array gives each cell its own previous pose.
    chain : bool
        Plan the cells as a sequence in the given order: each cell's
        previous pose is the one chosen for the last reachable cell
        before it (the first uses ``previous`` if given).  This is the
        greedy choice that keeps a run's total travel short; it loops
        in Python over the cells (about 2 s for 60,000 cells, against
        0.1 s without chain).

    Returns
    -------
    poses : ndarray ``(n, 4)``
        Arm angles in radians; NaN rows where a cell is unreachable.
    reachable : ndarray of bool ``(n,)``

    Notes
    -----
    An isotropic BRDF does not depend on the half-vector azimuth phi_h,
    so each cell's ``(theta_h, theta_d, phi_d)`` grid angles
    (:func:`gonio.reconstruction.grid.cell_angles`) can be measured at any
    phi_h: the candidates are the multiples of ``azimuth_step`` in
    ``[0, 2 pi)`` (only 0 and pi at ``theta_h = 0``, see
    :func:`gonio.devices.kinematics.cell_of_pose`).  Elevations and the arm
    angle do not depend on phi_h, so a cell that is grazing or blocked is
    so for every candidate; the azimuth range is what the choice can fix.
    Angles within :data:`gonio.devices.reach.ANGLE_TOLERANCE` outside a
    limit are snapped onto it.
    """
    flat = cell_indices(flat_indices).reshape(-1)
    n = flat.size
    if previous is None:
        prev_all = None
    else:
        prev_all = pose_array(previous)
        if prev_all.ndim == 1:
            prev_all = np.broadcast_to(prev_all, (n, 4))
        elif prev_all.shape != (n, 4):
            raise ValueError(f"previous must be one pose or one per cell ({n}, 4), got {prev_all.shape}")
        elif chain:
            raise ValueError("chain=True takes one previous pose (the start), not one per cell")
    poses = np.full((n, 4), np.nan)
    reachable = np.zeros(n, dtype=bool)
    last = None if prev_all is None else np.array(prev_all[0], dtype=float)
    for start in range(0, n, CHUNK):
        rows = slice(start, min(start + CHUNK, n))
        block = flat[rows]
        size = block.size
        fallback = np.zeros((size, 4)) if prev_all is None or chain else prev_all[rows]
        if chain and last is not None:
            fallback = np.broadcast_to(last, (size, 4))
        if prev_all is None and not chain:
            la, sa, azimuth_any, c = first_candidates(rig, block, fallback)
            any_ok = azimuth_any & c["elevation_ok"] & ~c["blocked"]
            chosen = np.stack([la, c["le"], sa, c["se"]], axis=-1)
            poses[rows] = np.where(any_ok[:, None], chosen, np.nan)
            reachable[rows] = any_ok
            continue
        c = candidates(rig, block, fallback)
        ok = c["azimuth_ok"] & (c["elevation_ok"] & ~c["blocked"])[:, None]
        any_ok = ok.any(axis=1)
        if chain:
            choice = _chain(rig, c, ok, any_ok, last)
            if any_ok.any():
                last_row = np.flatnonzero(any_ok)[-1]
                last = np.array([c["la"][last_row, choice[last_row]], c["le"][last_row],
                                 c["sa"][last_row, choice[last_row]], c["se"][last_row]])
        else:
            prev = np.asarray(prev_all[rows])
            t = np.where(ok, _candidate_times(rig, c, prev), np.inf)
            travel = np.abs(c["la"] - prev[:, 0:1]) + np.abs(c["sa"] - prev[:, 2:3])
            choice = _quickest(t, travel)
        r = np.arange(size)
        chosen = np.stack([c["la"][r, choice], c["le"], c["sa"][r, choice], c["se"]], axis=-1)
        poses[rows] = np.where(any_ok[:, None], chosen, np.nan)
        reachable[rows] = any_ok
    return poses, reachable


def _chain(rig, c, ok, any_ok, last):
    """Greedy sequential choice for :func:`poses_for_cells` with ``chain=True``.

    Arms at the normal take the running previous azimuth here (the block
    was built with the block's start pose as fallback), so the chosen
    poses agree with what the loop compared.
    """
    choice = np.zeros(len(any_ok), dtype=np.intp)
    la, sa, le, se = c["la"], c["sa"], c["le"].tolist(), c["se"].tolist()
    light_at_normal, sensor_at_normal = c["light_at_normal"].tolist(), c["sensor_at_normal"].tolist()
    lo, hi = rig.lower, rig.upper
    speed_la, speed_le, speed_sa, speed_se = map(float, rig.speeds)
    accel_la, accel_le, accel_sa, accel_se = map(float, rig.accels)
    # This loop is sequential (each choice starts where the last ended)
    # and runs once per planned cell: scalars are plain floats and each
    # row's candidates one small array, to keep numpy's per-call cost low.
    for row in np.flatnonzero(any_ok).tolist():
        options = np.flatnonzero(ok[row])
        if last is None:
            best = int(options[0])
        else:
            if light_at_normal[row]:
                la[row, options] = min(max(last[0], lo[0]), hi[0])
            if sensor_at_normal[row]:
                sa[row, options] = min(max(last[2], lo[2]), hi[2])
            d_la = np.abs(la[row, options] - last[0])
            d_sa = np.abs(sa[row, options] - last[2])
            # The elevation axes take the same time for every candidate, but
            # where they are the slowest they make candidates tie: include
            # them so ties are broken as without chain (_quickest).
            t_elev = max(trapezoid_time_scalar(abs(le[row] - last[1]), speed_le, accel_le),
                         trapezoid_time_scalar(abs(se[row] - last[3]), speed_se, accel_se))
            t = np.maximum(trapezoid_time(d_la, speed_la, accel_la), trapezoid_time(d_sa, speed_sa, accel_sa))
            np.maximum(t, t_elev, out=t)
            tied = t <= t.min() + _TIE_TIME
            best = int(options[np.argmin(np.where(tied, d_la + d_sa, np.inf))])
        choice[row] = best
        last = (float(la[row, best]), le[row], float(sa[row, best]), se[row])
    return choice


def pose_for_cell(rig, flat_index, previous: Pose | None = None) -> Pose | None:
    """The pose measuring one grid cell, or None if no phi_h makes it reachable.

    The single-cell form of :func:`poses_for_cells`: without ``previous``
    the reachable candidate with the smallest phi_h, with it the one with
    the shortest move time from ``previous`` (ties: the least azimuth
    travel, then the smallest phi_h).
    """
    poses, reachable = poses_for_cells(rig, [int(flat_index)], previous)
    return Pose(*(float(a) for a in poses[0])) if reachable[0] else None
