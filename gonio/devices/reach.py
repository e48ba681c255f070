"""What a rig can reach: whether it drives a pose, and which grid cells it can never measure.

gonio reconstructs a BRDF on the MERL half/difference grid
(:mod:`gonio.reconstruction.grid`); a rig measures one pair of directions
at a time.  For the rig at hand this module answers

* whether the rig drives a pose (:func:`check_pose`, vectorised
  :func:`check_poses`), with the protocol's reject codes ``RANGE`` (an axis
  outside its travel limits) and ``BLOCKED`` (the arms closer than
  ``min_arm_angle``: the sensor head shadows the light near
  retro-reflection);
* which arm angles can measure a grid cell: an isotropic sample leaves the
  half-vector azimuth ``phi_h`` free, and :func:`candidates` gives every
  ``phi_h`` candidate's pose and whether the rig reaches it (the planner's
  choice among them is :mod:`gonio.devices.cell_poses`);
* which cells it can never measure, and why (:func:`reachable_mask`,
  :func:`unreachable_causes`, :func:`unreachable_report`).

``rig`` is a :class:`gonio.devices.rig_model.RigModel`, whose methods of
the same names call these functions (and cache the whole-grid
:func:`reachability` per rig); use the methods.

Examples
--------
>>> from gonio.devices.base import Pose
>>> from gonio.devices.rig_model import RigModel
>>> rig = RigModel.default()
>>> rig.check_pose(Pose.from_degrees(0, 30, 0, 32))  # the arms 2 degrees apart
'BLOCKED'
"""

from __future__ import annotations

import math

import numpy as np

from ..reconstruction.geometry import geometric_valid_mask, io_from_half_diff
from ..reconstruction.grid import GRID_SHAPE, N_CELLS, cell_angles
from .base import Pose
from .kinematics import arm_angle, arm_angle_of_pose, pose_array, poses_of_directions
from .protocol import Reason

__all__ = [
    "ANGLE_TOLERANCE",
    "CHUNK",
    "candidates",
    "cell_indices",
    "check_pose",
    "check_poses",
    "first_candidates",
    "phi_h_candidates",
    "reachability",
    "reachable_mask",
    "unreachable_causes",
    "unreachable_report",
]

#: Radians.  The planner snaps an angle this close outside an axis limit onto
#: the limit, so that a cell whose grid angle lies exactly on a limit (e.g. an
#: elevation of 80 degrees computed as 80 + 1e-14) is not lost to rounding;
#: :func:`check_pose` itself is strict, like the rig's firmware.
ANGLE_TOLERANCE = 1e-9

#: Cells per block of the vectorised computations over many cells (bounds memory to ~10 MB per array).
CHUNK = 16384

_TWO_PI = 2.0 * math.pi
_AZIMUTH_AXES = (0, 2)


def cell_indices(flat_indices):
    """``flat_indices`` as an integer array (any shape), or ValueError if one is not a cell of the grid."""
    flat = np.asarray(flat_indices).astype(np.intp, copy=False)
    if flat.size and (flat.min() < 0 or flat.max() >= N_CELLS):
        raise ValueError(f"cell indices must be within 0..{N_CELLS - 1}")
    return flat


def phi_h_candidates(azimuth_step):
    """Half-vector azimuths the planner tries: multiples of ``azimuth_step`` in ``[0, 2 pi)``."""
    m = int(round(_TWO_PI / azimuth_step))
    return np.arange(m) * (_TWO_PI / m)


# ---------------------------------------------------------------------------
# Can the rig drive a pose


def _inside(rig, angles, axis=slice(None)):
    """Whether ``angles`` are within the travel limits of ``axis`` (default: ``(..., 4)``, every axis); NaN is not."""
    return (angles >= rig.lower[axis]) & (angles <= rig.upper[axis])


def check_poses(rig, poses):
    """Vectorised :func:`check_pose`: an object array ``(...)`` of None, ``"RANGE"`` or ``"BLOCKED"``."""
    p = pose_array(poses)
    out = np.full(p.shape[:-1], None, dtype=object)
    blocked = arm_angle(np.nan_to_num(p)) < rig.min_arm_angle
    out[blocked] = Reason.BLOCKED.value
    out[~np.all(_inside(rig, p), axis=-1)] = Reason.RANGE.value
    return out


def check_pose(rig, pose) -> str | None:
    """Why the rig would refuse to drive to ``pose``, or None if it can.

    ``"RANGE"`` if any axis is outside its travel limits (checked first,
    as the firmware does); ``"BLOCKED"`` if the light and the sensor
    directions are closer than ``min_arm_angle``.  The codes are the
    protocol's reject reasons (:class:`gonio.devices.protocol.Reason`),
    so a simulator can answer ``RJ <code>`` with them.  Strict: no
    tolerance at the limits.
    """
    if not isinstance(pose, Pose):
        return check_poses(rig, pose)[()]
    # One Pose (every MOVE the simulator answers): plain floats, the same rules.
    p = pose.as_tuple()
    for value, (low, high) in zip(p, rig.limits):
        if not low <= value <= high:  # "not inside", so NaN is out of range
            return Reason.RANGE.value
    return Reason.BLOCKED.value if arm_angle_of_pose(p) < rig.min_arm_angle else None


# ---------------------------------------------------------------------------
# The phi_h candidates of cells


def _snap(rig, values, axis):
    """Angles within ANGLE_TOLERANCE outside ``axis``'s limits, moved onto the limit."""
    lo, hi = rig.lower[axis], rig.upper[axis]
    values = np.where((values < lo) & (values >= lo - ANGLE_TOLERANCE), lo, values)
    return np.where((values > hi) & (values <= hi + ANGLE_TOLERANCE), hi, values)


def _fit_azimuth(rig, azimuth, axis):
    """Azimuths in ``(-pi, pi]`` moved by a turn when that brings them into the axis range.

    Matters only for a rig whose range is not centred on 0 (e.g. 0..360);
    where a range is wider than a turn the canonical value is kept if it
    fits.
    """
    lo, hi = rig.lower[axis], rig.upper[axis]
    # A turn up can help only if the range reaches beyond pi, a turn down
    # only below -pi; skipping the test otherwise halves the planner's time.
    if hi > math.pi:
        azimuth = np.where((azimuth < lo) & (azimuth + _TWO_PI <= hi + ANGLE_TOLERANCE),
                           azimuth + _TWO_PI, azimuth)
    if lo < -math.pi:
        azimuth = np.where((azimuth > hi) & (azimuth - _TWO_PI >= lo - ANGLE_TOLERANCE),
                           azimuth - _TWO_PI, azimuth)
    return _snap(rig, azimuth, axis)


def candidates(rig, flat, fallback, columns=None):
    """Everything the planner needs about cells ``flat`` (1-D) and each phi_h candidate.

    Rotating the sample frame by phi_h about the normal turns both arms'
    azimuths by phi_h and leaves the elevations and the angle between
    the arms alone, so those are computed once per cell (at phi_h = 0)
    and only the azimuths per candidate.  ``fallback`` ``(n, 4)`` gives
    the azimuth of an arm at elevation 0.  ``columns`` (indices into
    ``rig.phi_h_candidates``, default all) limits the candidates.

    Returns a dict of arrays: ``le``, ``se`` ``(n,)`` and ``la``, ``sa``
    ``(n, m)`` (the pose's angles per candidate), ``elevation_ok`` and
    ``blocked`` ``(n,)``, ``azimuth_ok`` ``(n, m)``, ``light_at_normal``
    and ``sensor_at_normal`` ``(n,)``.
    """
    theta_h, theta_d, phi_d = cell_angles(flat)
    wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
    base = poses_of_directions(wi, wo, np.full(4, np.nan))  # NaN azimuth: arm at the normal
    le = _snap(rig, base[:, 1], 1)
    se = _snap(rig, base[:, 3], 3)
    elevation_ok = _inside(rig, le, 1) & _inside(rig, se, 3)
    blocked = arm_angle(np.nan_to_num(base)) < rig.min_arm_angle
    every = np.arange(len(rig.phi_h_candidates)) if columns is None else np.asarray(columns, dtype=np.intp)
    phi = rig.phi_h_candidates[every]
    azimuths, azimuth_ok = [], []
    for axis, column in zip(_AZIMUTH_AXES, (0, 2)):
        a0 = base[:, column]
        az = a0[:, None] + phi[None, :]
        az = _fit_azimuth(rig, np.where(az > math.pi, az - _TWO_PI, az), axis)
        at_normal = np.isnan(a0)
        if at_normal.any():
            fb = np.clip(fallback[:, axis], rig.lower[axis], rig.upper[axis])
            az = np.where(at_normal[:, None], fb[:, None], az)
        azimuths.append(az)
        azimuth_ok.append(_inside(rig, az, axis))
    # At theta_h = 0 the half vector is the normal and phi_h is undefined:
    # cell_of_pose reads such a pose with phi_h = 0, so only phi_h = 0 and
    # phi_h = pi (the same cell by reciprocity) keep the cell's identity.
    allowed = np.ones((len(flat), len(phi)), dtype=bool)
    pole = np.unravel_index(flat, GRID_SHAPE)[0] == 0
    if pole.any():
        allowed[pole, :] = (every == 0) | (every == len(rig.phi_h_candidates) // 2)
    return {
        "le": le, "se": se, "la": azimuths[0], "sa": azimuths[1],
        "elevation_ok": elevation_ok, "blocked": blocked,
        "azimuth_ok": azimuth_ok[0] & azimuth_ok[1] & allowed,
        "light_at_normal": np.isnan(base[:, 0]), "sensor_at_normal": np.isnan(base[:, 2]),
    }


def first_candidates(rig, flat, fallback):
    """Each cell at its first phi_h candidate whose azimuths are in range (the choice without ``previous``).

    Returns ``(la, sa, azimuth_any, c)``: the azimuths of that candidate
    (those of phi_h = 0 where none is in range), whether one is, and
    :func:`candidates` of phi_h = 0 alone for the rest.  Most cells take
    phi_h = 0, so it is tried for every cell and the other candidates
    only where it fails: the argmax over all candidates, for a fraction
    of the full grid's cost.
    """
    c = candidates(rig, flat, fallback, columns=[0])
    la, sa = c["la"][:, 0].copy(), c["sa"][:, 0].copy()
    azimuth_any = c["azimuth_ok"][:, 0].copy()
    rest = np.flatnonzero(~azimuth_any)
    if rest.size:
        r = candidates(rig, flat[rest], fallback[rest])
        choice = np.argmax(r["azimuth_ok"], axis=1)
        rows = np.arange(rest.size)
        la[rest], sa[rest] = r["la"][rows, choice], r["sa"][rows, choice]
        azimuth_any[rest] = r["azimuth_ok"].any(axis=1)
    return la, sa, azimuth_any, c


# ---------------------------------------------------------------------------
# What the rig can measure


def reachability(rig):
    """Per valid cell: flat index, grazing, blocked, azimuth-fails flags (about a second; the rig caches it)."""
    flat = np.flatnonzero(geometric_valid_mask().reshape(-1))
    grazing = np.zeros(flat.size, dtype=bool)
    blocked = np.zeros(flat.size, dtype=bool)
    no_azimuth = np.zeros(flat.size, dtype=bool)
    for start in range(0, flat.size, CHUNK):
        rows = slice(start, start + CHUNK)
        block = flat[rows]
        _, _, azimuth_any, c = first_candidates(rig, block, np.zeros((block.size, 4)))
        grazing[rows] = ~c["elevation_ok"]
        blocked[rows] = c["blocked"]
        no_azimuth[rows] = ~azimuth_any
    return flat, grazing, blocked, no_azimuth


def reachable_mask(flags):
    """Bool array ``(90, 90, 180)``: valid cells the rig can measure at some phi_h.

    ``flags`` is the rig's :func:`reachability`.  Valid means
    :func:`gonio.reconstruction.geometry.geometric_valid_mask` (both
    directions above the horizon).  A cell is reachable when both
    elevations are within their axis limits, the arms are at least
    ``min_arm_angle`` apart and some phi_h candidate puts both azimuths in
    range -- exactly when :func:`gonio.devices.cell_poses.poses_for_cells` finds a pose.  A fresh
    array.
    """
    flat, grazing, blocked, no_azimuth = flags
    mask = np.zeros(N_CELLS, dtype=bool)
    mask[flat[~(grazing | blocked | no_azimuth)]] = True
    return mask.reshape(GRID_SHAPE)


def unreachable_causes(rig, flat_indices):
    """Why each cell cannot be measured: an object array of None (reachable) or a cause.

    The causes, in the order they are tested (the first one broken is
    given): ``"below_horizon"`` (not a valid cell,
    :func:`gonio.reconstruction.geometry.geometric_valid_mask`),
    ``"grazing"`` (an arm elevation outside its limits), ``"blocked"``
    (arms closer than ``min_arm_angle``), ``"azimuth_range"`` (no phi_h
    candidate puts both azimuths within their ranges).  The same rules
    as :func:`reachable_mask` and :func:`unreachable_report`, for a few
    cells a person asks about.
    """
    flat = cell_indices(flat_indices)
    shape = flat.shape
    flat = flat.reshape(-1)
    out = np.full(flat.size, None, dtype=object)
    valid = geometric_valid_mask().reshape(-1)[flat]
    for start in range(0, flat.size, CHUNK):
        rows = slice(start, start + CHUNK)
        block = flat[rows]
        _, _, azimuth_any, c = first_candidates(rig, block, np.zeros((block.size, 4)))
        cause = np.full(block.size, None, dtype=object)
        cause[~azimuth_any] = "azimuth_range"
        cause[c["blocked"]] = "blocked"
        cause[~c["elevation_ok"]] = "grazing"
        cause[~valid[rows]] = "below_horizon"
        out[rows] = cause
    return out.reshape(shape)


def unreachable_report(flags):
    """Counts of what the rig can and cannot measure, for a plan's report.

    ``flags`` is the rig's :func:`reachability`.

    Returns
    -------
    dict of int
        ``valid`` (cells above the horizon), ``reachable``,
        ``unreachable`` (``valid - reachable``), and the unreachable ones
        by cause, each counted under the first rule it breaks in this
        order (so the three sum to ``unreachable``): ``grazing`` (an arm
        elevation outside its limits; on the reference rig beyond 80
        degrees), ``blocked`` (arms closer than ``min_arm_angle``),
        ``azimuth_range`` (no phi_h candidate puts both azimuths within
        their ranges).  ``grazing_and_blocked`` counts the cells breaking
        both of the first two rules (included in ``grazing``).
    """
    _, grazing, blocked, no_azimuth = flags
    unreachable = grazing | blocked | no_azimuth
    return {
        "valid": int(grazing.size),
        "reachable": int((~unreachable).sum()),
        "unreachable": int(unreachable.sum()),
        "grazing": int(grazing.sum()),
        "blocked": int((blocked & ~grazing).sum()),
        "azimuth_range": int((no_azimuth & ~grazing & ~blocked).sum()),
        "grazing_and_blocked": int((grazing & blocked).sum()),
    }
