"""Arm angles, directions and grid cells: the rig's kinematics, without any rig's limits.

A pose is four arm angles in radians, in the order of
:data:`gonio.devices.base.AXES` (light azimuth, light elevation, sensor
azimuth, sensor elevation): a :class:`gonio.devices.base.Pose`, or for the
vectorised functions a float array ``(..., 4)``.  The sample lies
horizontal with its normal along +z, and an arm at azimuth A and elevation E
(from the normal, 0 = straight above) points along
``(sin E cos A, sin E sin A, cos E)`` (:func:`arm_direction`,
``docs/protocol.md`` section 5).

This module answers, for any rig:

* where the arms point (:func:`directions_of_poses`) and which arm angles
  point them somewhere (:func:`poses_of_directions`, :func:`pose_of_directions`);
* how far apart the arms are (:func:`arm_angle`, the shadowing rule's angle)
  and the light's foreshortening (:func:`cos_theta_i`);
* which MERL grid cell a pose measures (:func:`cell_of_pose`,
  vectorised :func:`cells_of_poses`).

The functions a simulator calls once per request (:func:`cell_of_pose`,
:func:`arm_angle_of_pose`, :func:`arm_direction`) have a plain-float path,
since numpy's per-call overhead would dominate there; the tests hold each
equal to its array form.

Examples
--------
>>> from gonio.devices.base import Pose
>>> from gonio.devices.kinematics import cell_of_pose
>>> pose = Pose.from_degrees(0, 30, 180, 30)
>>> cell_of_pose(pose)  # theta_h = 0, theta_d = 30 degrees, phi_d = 0
5400
"""

from __future__ import annotations

import math

import numpy as np

from ..reconstruction.geometry import half_diff_from_io, half_diff_of_pair
from ..reconstruction.grid import GRID_SHAPE, N_PHI_D, N_THETA_D, N_THETA_H
from .base import AXES, Pose

__all__ = [
    "NORMAL_TOLERANCE",
    "arm_angle",
    "arm_angle_of_pose",
    "arm_direction",
    "cell_of_pose",
    "cells_of_poses",
    "cos_theta_i",
    "directions_of_poses",
    "pose_array",
    "pose_of_directions",
    "poses_of_directions",
]

#: ``sin(elevation)`` below which a direction counts as the normal, whose
#: azimuth is undefined (see :func:`poses_of_directions`).
NORMAL_TOLERANCE = 1e-9

_HALF_PI = 0.5 * math.pi


def pose_array(poses):
    """``poses`` (a Pose, a sequence of 4 or an array ``(..., 4)``) as a float array ``(..., 4)``."""
    if isinstance(poses, Pose):
        return np.array(poses.as_tuple(), dtype=float)
    array = np.asarray(poses, dtype=float)
    if array.ndim == 0 or array.shape[-1] != 4:
        raise ValueError(f"poses must have 4 angles on the last axis {AXES}, got shape {array.shape}")
    return array


def arm_direction(azimuth, elevation, xp=math):
    """The unit direction ``(x, y, z)`` of an arm: ``(sin E cos A, sin E sin A, cos E)``.

    ``xp`` is the module doing the arithmetic: :mod:`math` (the default) for
    one arm in plain floats, :mod:`numpy` for arrays of angles (then each
    component is an array).
    """
    s = xp.sin(elevation)
    return s * xp.cos(azimuth), s * xp.sin(azimuth), xp.cos(elevation)


def directions_of_poses(poses):
    """Light and sensor unit directions ``(wi, wo)``, each ``(..., 3)``, of poses (a Pose gives two ``(3,)``)."""
    la, le, sa, se = np.moveaxis(pose_array(poses), -1, 0)
    return (np.stack(arm_direction(la, le, np), axis=-1),
            np.stack(arm_direction(sa, se, np), axis=-1))


def poses_of_directions(wi, wo, fallback=None):
    """Arm angles ``(..., 4)`` of light directions ``wi`` and sensor directions ``wo`` (``(..., 3)``).

    Azimuth is ``atan2(y, x)`` in ``(-pi, pi]`` and elevation ``acos(z)`` of
    the normalised direction (computed as ``atan2(hypot(x, y), z)``, which
    stays accurate next to the normal where ``acos`` loses half the digits).

    At elevation 0 (the arm straight above the sample, ``hypot(x, y)`` below
    :data:`NORMAL_TOLERANCE`) the azimuth is undefined: any value drives the
    same direction, so the arm keeps the azimuth of ``fallback`` (typically
    the previous pose, which saves a pointless azimuth move), or 0 without
    one.  ``fallback`` is a Pose or an array broadcasting against ``(..., 4)``;
    only its azimuths are used.

    The azimuths are not fitted into any rig's range here; the rig does that
    (:func:`gonio.devices.cell_poses.poses_for_cells`).
    """
    wi = np.asarray(wi, dtype=float)
    wo = np.asarray(wo, dtype=float)
    fb = np.zeros(4) if fallback is None else pose_array(fallback)

    def arm(w, fallback_azimuth):
        w = w / np.linalg.norm(w, axis=-1, keepdims=True)
        r = np.hypot(w[..., 0], w[..., 1])
        elevation = np.arctan2(r, w[..., 2])
        azimuth = np.where(r <= NORMAL_TOLERANCE, fallback_azimuth, np.arctan2(w[..., 1], w[..., 0]))
        return azimuth, elevation

    la, le = arm(wi, fb[..., 0])
    sa, se = arm(wo, fb[..., 2])
    return np.stack(np.broadcast_arrays(la, le, sa, se), axis=-1)


def pose_of_directions(wi, wo, fallback=None) -> Pose:
    """The :class:`Pose` of one light direction ``wi`` and one sensor direction ``wo``.

    See :func:`poses_of_directions` for the conventions; ``fallback`` (a Pose,
    e.g. the previous one) gives the azimuth of an arm at elevation 0.
    """
    angles = poses_of_directions(np.reshape(wi, 3), np.reshape(wo, 3), fallback)
    return Pose(*(float(a) for a in angles))


def arm_angle(poses):
    """Angle (radians) between the light and the sensor directions of poses.

    Computed as ``atan2(|wi x wo|, wi . wo)``, accurate also for nearly
    parallel arms, which is where the shadowing rule is decided.
    """
    wi, wo = directions_of_poses(poses)
    return np.arctan2(np.linalg.norm(np.cross(wi, wo), axis=-1), np.sum(wi * wo, axis=-1))


def arm_angle_of_pose(pose):
    """:func:`arm_angle` of one pose ``(la, le, sa, se)`` in plain floats (the simulator's per-move path)."""
    x1, y1, z1 = arm_direction(pose[0], pose[1])
    x2, y2, z2 = arm_direction(pose[2], pose[3])
    cx, cy, cz = y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), x1 * x2 + y1 * y2 + z1 * z2)


def cos_theta_i(pose):
    """``cos theta_i`` of poses: the cosine of the light's elevation from the sample normal.

    The foreshortening the host divides a reading by (``docs/protocol.md``
    section 6).  A float for a Pose, an array ``(...)`` for an array of poses.
    """
    if isinstance(pose, Pose):
        return math.cos(pose.light_elevation)
    return np.cos(pose_array(pose)[..., 1])


# ---------------------------------------------------------------------------
# Which cell a pose measured


def cells_of_poses(poses):
    """Vectorised :func:`cell_of_pose`: flat grid indices ``(...)`` of poses ``(..., 4)``."""
    p = pose_array(poses)
    if not np.all(np.isfinite(p)):
        raise ValueError("poses must be finite (an unreachable cell's NaN pose measures nothing)")
    wi, wo = directions_of_poses(p)
    theta_h, _, theta_d, phi_d = half_diff_from_io(wi, wo)
    if np.isnan(theta_h).any():
        raise ValueError("light and sensor directions opposite: the half vector is undefined")
    i = np.clip(np.rint(np.sqrt(np.maximum(theta_h, 0.0) / _HALF_PI) * N_THETA_H), 0, N_THETA_H - 1)
    # theta_h = 0: phi_h is undefined, read the pose with phi_h = 0 (d = wi).
    pole = i == 0
    if pole.any():
        theta_d = np.where(pole, np.arctan2(np.hypot(wi[..., 0], wi[..., 1]), wi[..., 2]), theta_d)
        phi_d = np.where(pole, np.arctan2(wi[..., 1], wi[..., 0]), phi_d)
    j = np.clip(np.rint(theta_d / _HALF_PI * N_THETA_D), 0, N_THETA_D - 1)
    phi_d = np.where(phi_d < 0, phi_d + math.pi, phi_d)  # reciprocity: phi_d + pi is the same cell
    k = np.mod(np.rint(phi_d / math.pi * N_PHI_D), N_PHI_D)
    k = np.where(j == 0, 0, k)  # theta_d = 0: phi_d undefined, every k is the same direction pair
    return np.ravel_multi_index((i.astype(np.intp), j.astype(np.intp), k.astype(np.intp)), GRID_SHAPE)


def cell_of_pose(pose) -> int:
    """Flat grid index (C order over ``(90, 90, 180)``) of the grid point nearest to a pose.

    The pose's half/difference angles give continuous index coordinates
    ``u_h = sqrt(theta_h / (pi/2)) * 90``, ``u_d = theta_d / (pi/2) * 90``
    and ``u_p = phi_d / pi * 180`` (``phi_d`` folded into ``[0, pi)`` by
    reciprocity), which are **rounded** to the nearest integer (``u_p``
    wrapping mod 180, the others clamped to the grid).

    Rounding, not the official reader's ``floor``
    (:func:`gonio.reconstruction.geometry.cell_index`): a MERL table's
    value at index ``i`` is the BRDF *at* the grid angle of ``i``, and the
    planner sends the rig to exactly those angles; after the trip through
    arm angles and back the coordinates come out as ``i +- 1e-12``, so
    ``floor`` would put about three quarters of the readings into the
    neighbouring cell.  The reader's floor is right for rendering
    (looking a table up at arbitrary directions), not for attributing a
    measurement.

    Degenerate points: where ``u_h`` rounds to 0 the half vector is the
    normal and ``phi_h`` undefined, so the pose is read with
    ``phi_h = 0`` (``theta_d, phi_d`` of ``wi`` itself); where ``u_d``
    rounds to 0 ``phi_d`` is undefined and ``k = 0``.
    """
    if not isinstance(pose, Pose):
        return int(cells_of_poses(pose))
    # One Pose (every MEAS the simulator answers): plain floats, the steps of cells_of_poses.
    p = pose.as_tuple()
    if not all(math.isfinite(a) for a in p):
        raise ValueError("poses must be finite (an unreachable cell's NaN pose measures nothing)")
    wi = arm_direction(p[0], p[1])
    theta_h, _, theta_d, phi_d = half_diff_of_pair(wi, arm_direction(p[2], p[3]))
    i = min(max(round(math.sqrt(max(theta_h, 0.0) / _HALF_PI) * N_THETA_H), 0), N_THETA_H - 1)
    if i == 0:
        theta_d = math.atan2(math.hypot(wi[0], wi[1]), wi[2])
        phi_d = math.atan2(wi[1], wi[0])
    j = min(max(round(theta_d / _HALF_PI * N_THETA_D), 0), N_THETA_D - 1)
    if phi_d < 0:
        phi_d += math.pi
    k = 0 if j == 0 else round(phi_d / math.pi * N_PHI_D) % N_PHI_D
    return (i * N_THETA_D + j) * N_PHI_D + k
