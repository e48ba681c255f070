"""How long the rig's axes take to move: the trapezoidal speed profile and the time of a move between poses.

Each axis starts at rest, accelerates at its ``accel`` up to its cruise
``speed``, cruises, and decelerates at ``accel`` to stop on its target.
Speeding up to full speed and stopping again covers ``speed**2 / accel``, so
the time over a distance ``d`` is

* ``t = 2 * sqrt(d / accel)`` for ``d <= speed**2 / accel`` (a short move
  never reaches full speed: the profile is a triangle),
* ``t = d / speed + speed / accel`` for a longer one;

the two agree at the boundary.  That formula is written here in two forms,
side by side: :func:`trapezoid_time` on arrays (the planner) and
:func:`trapezoid_time_scalar` on one plain float (the planner's per-cell
loop and the simulator's per-request path, where numpy's per-call overhead
would be most of the cost); the tests hold them equal.
:func:`trapezoid_travelled` is the distance covered a given time into the
same profile (where the simulator's axes are during a move).

A move between two poses (:func:`move_time`, vectorised :func:`move_times`)
starts the four axes together and lasts as long as its slowest axis, plus
the rig's settle time; :func:`move_timeout` is how long a host waits for
it (``docs/protocol.md`` section 5).  ``rig`` is a
:class:`gonio.devices.rig_model.RigModel` (its ``axes``, ``speeds``,
``accels`` and ``settle_time``); :meth:`RigModel.move_time
<gonio.devices.rig_model.RigModel.move_time>` and its siblings call these.

Examples
--------
>>> from gonio.devices.motion import trapezoid_time_scalar
>>> trapezoid_time_scalar(1.0, speed=1.0, accel=4.0)  # 0.25 to speed up and to stop, 0.75 cruising
1.25
"""

from __future__ import annotations

import math

import numpy as np

from .base import Pose
from .kinematics import pose_array

__all__ = [
    "SAME_POSE_TOLERANCE",
    "move_time",
    "move_timeout",
    "move_times",
    "trapezoid_time",
    "trapezoid_time_scalar",
    "trapezoid_travelled",
]

#: Radians.  A move whose every axis travels no more than this is no move:
#: :func:`move_time` gives 0 (the host need not send ``MOVE``).
SAME_POSE_TOLERANCE = 1e-12


def trapezoid_time(distance, speed, accel):
    """Rest-to-rest seconds of the trapezoidal profile over ``distance`` (array; its absolute value is used).

    The formula is the module's; ``speed`` and ``accel`` broadcast against
    ``distance`` (e.g. one value per axis on the last axis).
    """
    d = np.abs(np.asarray(distance, dtype=float))
    ramp = speed * speed / accel
    return np.where(d <= ramp, 2.0 * np.sqrt(d / accel), d / speed + speed / accel)


def trapezoid_time_scalar(distance, speed, accel):
    """:func:`trapezoid_time` of one distance >= 0, in plain floats."""
    if distance <= speed * speed / accel:
        return 2.0 * math.sqrt(distance / accel)
    return distance / speed + speed / accel


def trapezoid_travelled(distance, speed, accel, t):
    """Distance covered ``t`` seconds into the trapezoidal profile over ``distance`` >= 0 (plain floats).

    0 before the start, ``distance`` from the end of the profile on; in
    between the accelerating phase (``accel * t**2 / 2``), the cruise and the
    braking phase mirroring the first.  A triangular profile accelerates
    for half its time.
    """
    total = trapezoid_time_scalar(distance, speed, accel)
    if t <= 0.0:
        return 0.0
    if t >= total:
        return distance
    t_acc = min(speed / accel, total / 2.0)
    if t <= t_acc:
        return 0.5 * accel * t * t
    if t >= total - t_acc:
        rest = total - t
        return distance - 0.5 * accel * rest * rest
    return 0.5 * accel * t_acc * t_acc + speed * (t - t_acc)


def move_times(rig, poses_a, poses_b):
    """Vectorised :func:`move_time` over poses ``(..., 4)`` (broadcasting)."""
    a, b = pose_array(poses_a), pose_array(poses_b)
    d = np.abs(b - a)
    t = trapezoid_time(d, rig.speeds, rig.accels).max(axis=-1)
    same = np.all(d <= SAME_POSE_TOLERANCE, axis=-1)
    return np.where(same, 0.0, t + rig.settle_time)


def move_time(rig, a, b) -> float:
    """Seconds from the ``MOVE`` to pose ``b`` (starting at rest at ``a``) until readings may start.

    Every axis follows its own trapezoidal profile, all starting together,
    so the move lasts as long as its slowest axis, plus ``rig.settle_time``
    (``docs/protocol.md`` section 5).  Azimuth axes do not wrap (the
    sensor's cable, the light's stops): the distance is ``|b - a|``.

    An identical pose (every axis within :data:`SAME_POSE_TOLERANCE`)
    takes 0: nothing moves, so nothing needs to settle and the host need
    not send a ``MOVE`` at all.  Any real move includes the settle time.
    """
    if not (isinstance(a, Pose) and isinstance(b, Pose)):
        return float(move_times(rig, a, b))
    # Two Poses (the driver's time-out and the simulator's clock, per move): plain floats.
    d = [abs(y - x) for x, y in zip(a.as_tuple(), b.as_tuple())]
    if not all(math.isfinite(x) for x in d):
        return float(move_times(rig, a, b))
    if all(x <= SAME_POSE_TOLERANCE for x in d):
        return 0.0
    return max(trapezoid_time_scalar(x, axis.speed, axis.accel) for x, axis in zip(d, rig.axes)) + rig.settle_time


def move_timeout(rig, a, b) -> float:
    """How long a host waits for a move to settle before ``STOP``: ``2 * move_time + 1`` s.

    Twice the model's prediction absorbs a rig a little slower than its
    data sheet; the extra second covers polling and a move of nothing
    (``docs/protocol.md`` section 5).
    """
    return 2.0 * move_time(rig, a, b) + 1.0
