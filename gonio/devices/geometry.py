"""The rig model: axis limits, collisions, motion timing and the map between poses and grid cells.

A gonioreflectometer measures one pair of directions at a time, and gonio
reconstructs a BRDF on the MERL half/difference grid (``gonio.reconstruction.grid``).
Planning a measurement run needs to know, for the rig at hand,

* which arm angles drive a grid cell (:meth:`RigModel.pose_for_cell`,
  vectorised :meth:`RigModel.poses_for_cells`), choosing the free half-vector
  azimuth ``phi_h`` of an isotropic sample so that the rig can reach the pose
  and the move from the previous pose is short;
* whether the rig can drive a pose at all (:meth:`RigModel.check_pose`, with
  the protocol's reject codes ``RANGE`` and ``BLOCKED``), and which cells it
  can never measure (:meth:`RigModel.reachable_mask`,
  :meth:`RigModel.unreachable_report`);
* how long a move takes (:meth:`RigModel.move_time`), which gives both the
  duration of a plan and the host's timeout of a ``MOVE``
  (:meth:`RigModel.move_timeout`, ``docs/protocol.md`` section 5);
* and, when readings come back, which cell a pose measured
  (:meth:`RigModel.cell_of_pose`).

The numbers come from a small TOML file a person edits (degrees, seconds):
the reference rig's is packaged as ``gonio/devices/default_rig.toml``
(:meth:`RigModel.default`); a lab with another rig writes its own and loads
it with :meth:`RigModel.load`, which checks every key and says what is wrong
and where (:class:`RigConfigError`).  Inside gonio everything is radians.

Poses are :class:`gonio.devices.base.Pose` values, or for the vectorised
functions float arrays ``(..., 4)`` in the order of
:data:`gonio.devices.base.AXES`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import GonioError
from ..files import read_text
from ..reconstruction.geometry import geometric_valid_mask, half_diff_from_io, half_diff_of_pair, io_from_half_diff
from ..reconstruction.grid import GRID_SHAPE, N_CELLS, N_PHI_D, N_THETA_D, N_THETA_H, cell_angles
from .base import AXES, Pose
from .protocol import Reason

__all__ = [
    "ANGLE_TOLERANCE",
    "Axis",
    "DEFAULT_RIG_FILE",
    "RigConfigError",
    "RigModel",
    "arm_angle",
    "cos_theta_i",
    "directions_of_poses",
    "pose_of_directions",
    "poses_of_directions",
]

#: Name of the reference rig's geometry file inside the ``gonio.devices`` package.
DEFAULT_RIG_FILE = "default_rig.toml"

#: Radians.  The planner snaps an angle this close outside an axis limit onto
#: the limit, so that a cell whose grid angle lies exactly on a limit (e.g. an
#: elevation of 80 degrees computed as 80 + 1e-14) is not lost to rounding;
#: :meth:`RigModel.check_pose` itself is strict, like the rig's firmware.
ANGLE_TOLERANCE = 1e-9

#: ``sin(elevation)`` below which a direction counts as the normal, whose
#: azimuth is undefined (see :func:`poses_of_directions`).
NORMAL_TOLERANCE = 1e-9

#: Radians.  A move whose every axis travels no more than this is no move:
#: :meth:`RigModel.move_time` gives 0 (the host need not send ``MOVE``).
SAME_POSE_TOLERANCE = 1e-12

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
_TIE_TIME = 1e-9  # seconds: move times closer than this are a tie
_CHUNK = 16384  # cells per block in the vectorised planner (bounds memory to ~10 MB per array)
_AZIMUTH_AXES = (0, 2)
_ELEVATION_AXES = (1, 3)

_TOP_KEYS = ("name", "settle_time", "min_arm_angle", "azimuth_step", "axes")
_AXIS_KEYS = ("min", "max", "speed", "accel")


class RigConfigError(GonioError, ValueError):
    """A rig geometry file (or dict) that is not a valid rig.

    The message names the file, the key (dotted, e.g. ``axes.light_azimuth.speed``)
    and what is accepted, so that whoever edits the file can fix it without
    reading this module; ``source`` and ``key`` hold the first two.
    """

    def __init__(self, source, key, message):
        self.source = str(source)
        self.key = key
        where = f"key '{key}'" if key else "file"
        super().__init__(f"rig geometry {self.source}: {where}: {message}")


@dataclass(frozen=True)
class Axis:
    """One motion axis: travel limits (radians), cruise speed (rad/s) and acceleration (rad/s^2)."""

    name: str
    minimum: float
    maximum: float
    speed: float
    accel: float

    def contains(self, angle):
        """Whether ``angle`` (radians) is within the travel limits, ends included."""
        return self.minimum <= angle <= self.maximum

    def travel_time(self, distance):
        """Seconds to travel ``distance`` radians from rest to rest (see :func:`_trapezoid_time`)."""
        return _scalar_trapezoid_time(abs(float(distance)), self.speed, self.accel)


def _quickest(times, travel):
    """Index (along the last axis) of the shortest time; ties go to the least azimuth travel, then the first.

    Where the elevation axes are the slowest, many phi_h candidates take the
    same time; of those the one turning the azimuths least is kept, which
    spares the arms (and the sensor's cable) a pointless swing and leaves
    them near the next cells of a run.
    """
    tied = times <= np.min(times, axis=-1, keepdims=True) + _TIE_TIME
    return np.argmin(np.where(tied, travel, np.inf), axis=-1)


def _trapezoid_time(distance, speed, accel):
    """Rest-to-rest time of a trapezoidal speed profile over ``distance`` (>= 0).

    The axis accelerates at ``accel`` up to ``speed``, cruises and decelerates
    at ``accel``.  Accelerating to full speed and stopping again covers
    ``speed**2 / accel``; a shorter move never reaches full speed and its
    profile is a triangle, ``t = 2 * sqrt(d / accel)``; a longer one takes
    ``t = d / speed + speed / accel``.  The two agree at the boundary.
    """
    d = np.abs(np.asarray(distance, dtype=float))
    ramp = speed * speed / accel
    return np.where(d <= ramp, 2.0 * np.sqrt(d / accel), d / speed + speed / accel)


def _scalar_trapezoid_time(distance, speed, accel):
    """:func:`_trapezoid_time` of one distance >= 0, in plain floats (the planner calls it per cell)."""
    if distance <= speed * speed / accel:
        return 2.0 * math.sqrt(distance / accel)
    return distance / speed + speed / accel


# ---------------------------------------------------------------------------
# Kinematics: poses <-> directions (no rig limits involved)


def _pose_array(poses):
    """``poses`` (a Pose, a sequence of 4 or an array ``(..., 4)``) as a float array ``(..., 4)``."""
    if isinstance(poses, Pose):
        return np.array(poses.as_tuple(), dtype=float)
    array = np.asarray(poses, dtype=float)
    if array.ndim == 0 or array.shape[-1] != 4:
        raise ValueError(f"poses must have 4 angles on the last axis {AXES}, got shape {array.shape}")
    return array


def directions_of_poses(poses):
    """Light and sensor unit directions ``(wi, wo)``, each ``(..., 3)``, of poses.

    The same formula as :meth:`Pose.directions` (``docs/protocol.md``
    section 5), vectorised over any number of poses.
    """
    p = _pose_array(poses)
    la, le, sa, se = np.moveaxis(p, -1, 0)

    def unit(azimuth, elevation):
        s = np.sin(elevation)
        return np.stack([s * np.cos(azimuth), s * np.sin(azimuth), np.cos(elevation)], axis=-1)

    return unit(la, le), unit(sa, se)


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
    (:meth:`RigModel.poses_for_cells`).
    """
    wi = np.asarray(wi, dtype=float)
    wo = np.asarray(wo, dtype=float)
    fb = np.zeros(4) if fallback is None else _pose_array(fallback)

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


def _unit_of_arm(azimuth, elevation):
    """The unit direction of one arm, in plain floats (:func:`directions_of_poses`' formula)."""
    s = math.sin(elevation)
    return s * math.cos(azimuth), s * math.sin(azimuth), math.cos(elevation)


def _arm_angle_of_pose(pose):
    """:func:`arm_angle` of one pose ``(la, le, sa, se)``, in plain floats (a per-move path)."""
    x1, y1, z1 = _unit_of_arm(pose[0], pose[1])
    x2, y2, z2 = _unit_of_arm(pose[2], pose[3])
    cx, cy, cz = y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), x1 * x2 + y1 * y2 + z1 * z2)


def arm_angle(poses):
    """Angle (radians) between the light and the sensor directions of poses.

    Computed as ``atan2(|wi x wo|, wi . wo)``, accurate also for nearly
    parallel arms, which is where the shadowing rule is decided.
    """
    wi, wo = directions_of_poses(poses)
    return np.arctan2(np.linalg.norm(np.cross(wi, wo), axis=-1), np.sum(wi * wo, axis=-1))


def cos_theta_i(pose):
    """``cos theta_i`` of poses: the cosine of the light's elevation from the sample normal.

    The foreshortening the host divides a reading by (``docs/protocol.md``
    section 6).  A float for a Pose, an array ``(...)`` for an array of poses.
    """
    if isinstance(pose, Pose):
        return math.cos(pose.light_elevation)
    return np.cos(_pose_array(pose)[..., 1])


# ---------------------------------------------------------------------------
# Validation of a rig description (degrees, as in the TOML file)


def _number(source, table, key, dotted, accepted):
    """``table[key]`` as a finite float, or RigConfigError naming ``dotted`` and ``accepted``."""
    if key not in table:
        raise RigConfigError(source, dotted, f"missing; expected {accepted}")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RigConfigError(source, dotted, f"expected {accepted}, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise RigConfigError(source, dotted, f"expected {accepted}, got {value!r}")
    return value


def _table(source, value, dotted, accepted_keys):
    """``value`` as a dict without unknown keys, or RigConfigError."""
    if not isinstance(value, dict):
        raise RigConfigError(source, dotted, f"expected a table with keys {', '.join(accepted_keys)}, "
                                             f"got {type(value).__name__} {value!r}")
    for key in value:
        if key not in accepted_keys:
            name = f"{dotted}.{key}" if dotted else key
            raise RigConfigError(source, name, f"unknown key; accepted: {', '.join(accepted_keys)}")
    return value


def _axis_from_dict(source, name, table):
    dotted = f"axes.{name}"
    table = _table(source, table, dotted, _AXIS_KEYS)
    azimuth = name.endswith("azimuth")
    lo_limit, hi_limit = (-360.0, 360.0) if azimuth else (0.0, 90.0)
    kind = "azimuth" if azimuth else "elevation from the normal"
    accepted = f"a number of degrees ({kind}) within {lo_limit:g}..{hi_limit:g}"
    lo = _number(source, table, "min", f"{dotted}.min", accepted)
    hi = _number(source, table, "max", f"{dotted}.max", accepted)
    for key, value in (("min", lo), ("max", hi)):
        if not lo_limit <= value <= hi_limit:
            raise RigConfigError(source, f"{dotted}.{key}", f"expected {accepted}, got {value:g}")
    if lo >= hi:
        raise RigConfigError(source, f"{dotted}.min", f"must be below {dotted}.max (got min {lo:g}, max {hi:g})")
    speed = _number(source, table, "speed", f"{dotted}.speed", "a positive number (degrees per second)")
    if speed <= 0:
        raise RigConfigError(source, f"{dotted}.speed", f"expected a positive number (degrees per second), got {speed:g}")
    accel = _number(source, table, "accel", f"{dotted}.accel", "a positive number (degrees per second squared)")
    if accel <= 0:
        raise RigConfigError(source, f"{dotted}.accel",
                             f"expected a positive number (degrees per second squared), got {accel:g}")
    return Axis(name, math.radians(lo), math.radians(hi), math.radians(speed), math.radians(accel))


# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RigModel:
    """Geometry and motion of one gonioreflectometer (radians, seconds).

    Build one with :meth:`default` (the reference rig), :meth:`load` (a lab's
    TOML file) or :meth:`from_dict` (the same structure in degrees, e.g. a
    variant in a test); all three validate.  Instances are immutable and
    cache their reachability map, so share them.

    Collision rules (:meth:`check_pose`): an axis outside its travel limits is
    ``RANGE``; light and sensor directions closer than ``min_arm_angle`` are
    ``BLOCKED`` (the sensor head shadows the light near retro-reflection).
    No other rule: the two arms are on separate azimuth stages and the
    elevation limits keep them above the sample.
    """

    axes: tuple[Axis, Axis, Axis, Axis]
    settle_time: float
    min_arm_angle: float
    azimuth_step: float
    name: str = "rig"
    source: str = field(default="<dict>", compare=False)

    # -- construction ------------------------------------------------------

    @classmethod
    def from_dict(cls, data, source="<dict>"):
        """A rig from the TOML structure (degrees, seconds); see ``default_rig.toml``.

        Raises :class:`RigConfigError` naming ``source`` and the key for a
        missing or unknown key, a value of the wrong type, a limit outside the
        accepted span, ``min >= max``, a speed or acceleration that is not
        positive, a negative settle time, ``min_arm_angle`` outside 0..180 or
        an ``azimuth_step`` that does not divide 180.
        """
        data = _table(source, data, "", _TOP_KEYS)
        name = data.get("name", "rig")
        if not isinstance(name, str):
            raise RigConfigError(source, "name", f"expected a string, got {type(name).__name__} {name!r}")
        settle = _number(source, data, "settle_time", "settle_time", "a number of seconds >= 0")
        if settle < 0:
            raise RigConfigError(source, "settle_time", f"expected a number of seconds >= 0, got {settle:g}")
        accepted = "a number of degrees >= 0 and below 180"
        arm = _number(source, data, "min_arm_angle", "min_arm_angle", accepted)
        if not 0 <= arm < 180:
            raise RigConfigError(source, "min_arm_angle", f"expected {accepted}, got {arm:g}")
        accepted = "a positive number of degrees that divides 180 (e.g. 1, 2.5, 5, 10)"
        step = _number(source, data, "azimuth_step", "azimuth_step", accepted)
        if not (0 < step <= 180 and abs(180 / step - round(180 / step)) < 1e-9):
            raise RigConfigError(source, "azimuth_step", f"expected {accepted}, got {step:g}")
        if "axes" not in data:
            raise RigConfigError(source, "axes", f"missing; expected tables axes.{', axes.'.join(AXES)}")
        axes_table = _table(source, data["axes"], "axes", AXES)
        for axis_name in AXES:
            if axis_name not in axes_table:
                raise RigConfigError(source, f"axes.{axis_name}",
                                     f"missing; expected a table with keys {', '.join(_AXIS_KEYS)}")
        axes = tuple(_axis_from_dict(source, n, axes_table[n]) for n in AXES)
        return cls(axes, settle, math.radians(arm), math.radians(step), name, str(source))

    @classmethod
    def load(cls, path):
        """The rig described by the TOML file at ``path`` (validated, see :meth:`from_dict`)."""
        path = Path(path)
        text = read_text(path, lambda message: RigConfigError(path, None, message))
        return cls._from_text(text, str(path))

    @classmethod
    def _from_text(cls, text, source):
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise RigConfigError(source, None, f"not valid TOML ({error})") from error
        return cls.from_dict(data, source)

    @classmethod
    def default(cls):
        """The reference rig, from the packaged ``default_rig.toml`` (loaded once, shared)."""
        return _default_rig()

    def as_dict(self):
        """The TOML structure of this rig, in degrees (``from_dict(as_dict())`` gives it back)."""
        return {
            "name": self.name,
            "settle_time": self.settle_time,
            "min_arm_angle": math.degrees(self.min_arm_angle),
            "azimuth_step": math.degrees(self.azimuth_step),
            "axes": {
                a.name: {"min": math.degrees(a.minimum), "max": math.degrees(a.maximum),
                         "speed": math.degrees(a.speed), "accel": math.degrees(a.accel)}
                for a in self.axes
            },
        }

    def axis(self, name):
        """The :class:`Axis` called ``name`` (one of :data:`gonio.devices.base.AXES`)."""
        return self.axes[AXES.index(name)]

    @cached_property
    def lower(self):
        """Lower travel limits, array ``(4,)`` in the order of ``AXES`` (radians)."""
        return np.array([a.minimum for a in self.axes])

    @cached_property
    def upper(self):
        """Upper travel limits, array ``(4,)`` (radians)."""
        return np.array([a.maximum for a in self.axes])

    @cached_property
    def speeds(self):
        return np.array([a.speed for a in self.axes])

    @cached_property
    def accels(self):
        return np.array([a.accel for a in self.axes])

    @cached_property
    def phi_h_candidates(self):
        """Half-vector azimuths the planner tries: multiples of ``azimuth_step`` in ``[0, 2 pi)``."""
        m = int(round(_TWO_PI / self.azimuth_step))
        return np.arange(m) * (_TWO_PI / m)

    # -- can the rig drive a pose ------------------------------------------

    def _out_of_range(self, p):
        # Written as "not inside" so that NaN counts as out of range.
        return ~np.all((p >= self.lower) & (p <= self.upper), axis=-1)

    def check_poses(self, poses):
        """Vectorised :meth:`check_pose`: an object array ``(...)`` of None, ``"RANGE"`` or ``"BLOCKED"``."""
        p = _pose_array(poses)
        out = np.full(p.shape[:-1], None, dtype=object)
        blocked = arm_angle(np.nan_to_num(p)) < self.min_arm_angle
        out[blocked] = Reason.BLOCKED.value
        out[self._out_of_range(p)] = Reason.RANGE.value
        return out

    def check_pose(self, pose) -> str | None:
        """Why the rig would refuse to drive to ``pose``, or None if it can.

        ``"RANGE"`` if any axis is outside its travel limits (checked first,
        as the firmware does); ``"BLOCKED"`` if the light and the sensor
        directions are closer than ``min_arm_angle``.  The codes are the
        protocol's reject reasons (:class:`gonio.devices.protocol.Reason`),
        so a simulator can answer ``RJ <code>`` with them.  Strict: no
        tolerance at the limits.
        """
        if not isinstance(pose, Pose):
            return self.check_poses(pose)[()]
        # One Pose (every MOVE the simulator answers): plain floats, the same rules.
        p = pose.as_tuple()
        for value, low, high in zip(p, self._limits_low, self._limits_high):
            if not low <= value <= high:  # "not inside", so NaN is out of range
                return Reason.RANGE.value
        return Reason.BLOCKED.value if _arm_angle_of_pose(p) < self.min_arm_angle else None

    @cached_property
    def _limits_low(self):
        return tuple(float(a.minimum) for a in self.axes)

    @cached_property
    def _limits_high(self):
        return tuple(float(a.maximum) for a in self.axes)

    # -- which pose measures a cell -----------------------------------------

    def _snap(self, values, axis):
        """Angles within ANGLE_TOLERANCE outside ``axis``'s limits, moved onto the limit."""
        lo, hi = self.lower[axis], self.upper[axis]
        values = np.where((values < lo) & (values >= lo - ANGLE_TOLERANCE), lo, values)
        return np.where((values > hi) & (values <= hi + ANGLE_TOLERANCE), hi, values)

    def _fit_azimuth(self, azimuth, axis):
        """Azimuths in ``(-pi, pi]`` moved by a turn when that brings them into the axis range.

        Matters only for a rig whose range is not centred on 0 (e.g. 0..360);
        where a range is wider than a turn the canonical value is kept if it
        fits.
        """
        lo, hi = self.lower[axis], self.upper[axis]
        # A turn up can help only if the range reaches beyond pi, a turn down
        # only below -pi; skipping the test otherwise halves the planner's time.
        if hi > math.pi:
            azimuth = np.where((azimuth < lo) & (azimuth + _TWO_PI <= hi + ANGLE_TOLERANCE),
                               azimuth + _TWO_PI, azimuth)
        if lo < -math.pi:
            azimuth = np.where((azimuth > hi) & (azimuth - _TWO_PI >= lo - ANGLE_TOLERANCE),
                               azimuth - _TWO_PI, azimuth)
        return self._snap(azimuth, axis)

    def _candidates(self, flat, fallback, columns=None):
        """Everything the planner needs about cells ``flat`` (1-D) and each phi_h candidate.

        Rotating the sample frame by phi_h about the normal turns both arms'
        azimuths by phi_h and leaves the elevations and the angle between
        the arms alone, so those are computed once per cell (at phi_h = 0)
        and only the azimuths per candidate.  ``fallback`` ``(n, 4)`` gives
        the azimuth of an arm at elevation 0.  ``columns`` (indices into
        :attr:`phi_h_candidates`, default all) limits the candidates.
        """
        theta_h, theta_d, phi_d = cell_angles(flat)
        wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
        base = poses_of_directions(wi, wo, np.full(4, np.nan))  # NaN azimuth: arm at the normal
        le = self._snap(base[:, 1], 1)
        se = self._snap(base[:, 3], 3)
        elevation_ok = ((le >= self.lower[1]) & (le <= self.upper[1])
                        & (se >= self.lower[3]) & (se <= self.upper[3]))
        blocked = arm_angle(np.nan_to_num(base)) < self.min_arm_angle
        every = np.arange(len(self.phi_h_candidates)) if columns is None else np.asarray(columns, dtype=np.intp)
        phi = self.phi_h_candidates[every]
        azimuths, azimuth_ok = [], []
        for axis, column in zip(_AZIMUTH_AXES, (0, 2)):
            a0 = base[:, column]
            az = a0[:, None] + phi[None, :]
            az = self._fit_azimuth(np.where(az > math.pi, az - _TWO_PI, az), axis)
            at_normal = np.isnan(a0)
            if at_normal.any():
                fb = np.clip(fallback[:, axis], self.lower[axis], self.upper[axis])
                az = np.where(at_normal[:, None], fb[:, None], az)
            azimuths.append(az)
            azimuth_ok.append((az >= self.lower[axis]) & (az <= self.upper[axis]))
        # At theta_h = 0 the half vector is the normal and phi_h is undefined:
        # cell_of_pose reads such a pose with phi_h = 0, so only phi_h = 0 and
        # phi_h = pi (the same cell by reciprocity) keep the cell's identity.
        allowed = np.ones((len(flat), len(phi)), dtype=bool)
        pole = np.unravel_index(flat, GRID_SHAPE)[0] == 0
        if pole.any():
            allowed[pole, :] = (every == 0) | (every == len(self.phi_h_candidates) // 2)
        return {
            "le": le, "se": se, "la": azimuths[0], "sa": azimuths[1],
            "elevation_ok": elevation_ok, "blocked": blocked,
            "azimuth_ok": azimuth_ok[0] & azimuth_ok[1] & allowed,
            "light_at_normal": np.isnan(base[:, 0]), "sensor_at_normal": np.isnan(base[:, 2]),
        }

    def _first_candidates(self, flat, fallback):
        """Each cell at its first phi_h candidate whose azimuths are in range (the choice without ``previous``).

        Returns ``(la, sa, azimuth_any, c)``: the azimuths of that candidate
        (those of phi_h = 0 where none is in range), whether one is, and
        :meth:`_candidates` of phi_h = 0 alone for the rest.  Most cells take
        phi_h = 0, so it is tried for every cell and the other candidates
        only where it fails: the argmax over all candidates, for a fraction
        of the full grid's cost.
        """
        c = self._candidates(flat, fallback, columns=[0])
        la, sa = c["la"][:, 0].copy(), c["sa"][:, 0].copy()
        azimuth_any = c["azimuth_ok"][:, 0].copy()
        rest = np.flatnonzero(~azimuth_any)
        if rest.size:
            r = self._candidates(flat[rest], fallback[rest])
            choice = np.argmax(r["azimuth_ok"], axis=1)
            rows = np.arange(rest.size)
            la[rest], sa[rest] = r["la"][rows, choice], r["sa"][rows, choice]
            azimuth_any[rest] = r["azimuth_ok"].any(axis=1)
        return la, sa, azimuth_any, c

    def _candidate_times(self, c, prev):
        """Move time ``(n, m)`` of every candidate (without the settle time) from ``prev`` ``(n, 4)``."""
        t = np.maximum(_trapezoid_time(c["la"] - prev[:, 0:1], self.speeds[0], self.accels[0]),
                       _trapezoid_time(c["sa"] - prev[:, 2:3], self.speeds[2], self.accels[2]))
        t_elev = np.maximum(_trapezoid_time(c["le"] - prev[:, 1], self.speeds[1], self.accels[1]),
                            _trapezoid_time(c["se"] - prev[:, 3], self.speeds[3], self.accels[3]))
        return np.maximum(t, t_elev[:, None])

    def poses_for_cells(self, flat_indices, previous=None, chain=False):
        """Poses measuring grid cells, vectorised; what a plan uses.

        Parameters
        ----------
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
        :meth:`cell_of_pose`).  Elevations and the arm angle do not depend on
        phi_h, so a cell that is grazing or blocked is so for every
        candidate; the azimuth range is what the choice can fix.  Angles
        within :data:`ANGLE_TOLERANCE` outside a limit are snapped onto it.
        """
        flat = np.asarray(flat_indices).astype(np.intp, copy=False).reshape(-1)
        if flat.size and (flat.min() < 0 or flat.max() >= N_CELLS):
            raise ValueError(f"cell indices must be within 0..{N_CELLS - 1}")
        n = flat.size
        if previous is None:
            prev_all = None
        else:
            prev_all = _pose_array(previous)
            if prev_all.ndim == 1:
                prev_all = np.broadcast_to(prev_all, (n, 4))
            elif prev_all.shape != (n, 4):
                raise ValueError(f"previous must be one pose or one per cell ({n}, 4), got {prev_all.shape}")
            elif chain:
                raise ValueError("chain=True takes one previous pose (the start), not one per cell")
        poses = np.full((n, 4), np.nan)
        reachable = np.zeros(n, dtype=bool)
        last = None if prev_all is None else np.array(prev_all[0], dtype=float)
        for start in range(0, n, _CHUNK):
            rows = slice(start, min(start + _CHUNK, n))
            block = flat[rows]
            size = block.size
            fallback = np.zeros((size, 4)) if prev_all is None or chain else prev_all[rows]
            if chain and last is not None:
                fallback = np.broadcast_to(last, (size, 4))
            if prev_all is None and not chain:
                la, sa, azimuth_any, c = self._first_candidates(block, fallback)
                any_ok = azimuth_any & c["elevation_ok"] & ~c["blocked"]
                chosen = np.stack([la, c["le"], sa, c["se"]], axis=-1)
                poses[rows] = np.where(any_ok[:, None], chosen, np.nan)
                reachable[rows] = any_ok
                continue
            c = self._candidates(block, fallback)
            ok = c["azimuth_ok"] & (c["elevation_ok"] & ~c["blocked"])[:, None]
            any_ok = ok.any(axis=1)
            if chain:
                choice = self._chain(c, ok, any_ok, last)
                if any_ok.any():
                    last_row = np.flatnonzero(any_ok)[-1]
                    last = np.array([c["la"][last_row, choice[last_row]], c["le"][last_row],
                                     c["sa"][last_row, choice[last_row]], c["se"][last_row]])
            else:
                prev = np.asarray(prev_all[rows])
                t = np.where(ok, self._candidate_times(c, prev), np.inf)
                travel = np.abs(c["la"] - prev[:, 0:1]) + np.abs(c["sa"] - prev[:, 2:3])
                choice = _quickest(t, travel)
            r = np.arange(size)
            chosen = np.stack([c["la"][r, choice], c["le"], c["sa"][r, choice], c["se"]], axis=-1)
            poses[rows] = np.where(any_ok[:, None], chosen, np.nan)
            reachable[rows] = any_ok
        return poses, reachable

    def _chain(self, c, ok, any_ok, last):
        """Greedy sequential choice for :meth:`poses_for_cells` with ``chain=True``.

        Arms at the normal take the running previous azimuth here (the block
        was built with the block's start pose as fallback), so the chosen
        poses agree with what the loop compared.
        """
        choice = np.zeros(len(any_ok), dtype=np.intp)
        la, sa, le, se = c["la"], c["sa"], c["le"].tolist(), c["se"].tolist()
        light_at_normal, sensor_at_normal = c["light_at_normal"].tolist(), c["sensor_at_normal"].tolist()
        lo, hi = self.lower, self.upper
        speed_la, speed_le, speed_sa, speed_se = map(float, self.speeds)
        accel_la, accel_le, accel_sa, accel_se = map(float, self.accels)
        # This loop is sequential (each choice starts where the last ended)
        # and runs once per planned cell: scalars are plain floats and each
        # row's candidates one small array, to keep numpy's per-call cost low.
        for row in np.flatnonzero(any_ok).tolist():
            candidates = np.flatnonzero(ok[row])
            if last is None:
                best = int(candidates[0])
            else:
                if light_at_normal[row]:
                    la[row, candidates] = min(max(last[0], lo[0]), hi[0])
                if sensor_at_normal[row]:
                    sa[row, candidates] = min(max(last[2], lo[2]), hi[2])
                d_la = np.abs(la[row, candidates] - last[0])
                d_sa = np.abs(sa[row, candidates] - last[2])
                # The elevation axes take the same time for every candidate, but
                # where they are the slowest they make candidates tie: include
                # them so ties are broken as without chain (_quickest).
                t_elev = max(_scalar_trapezoid_time(abs(le[row] - last[1]), speed_le, accel_le),
                             _scalar_trapezoid_time(abs(se[row] - last[3]), speed_se, accel_se))
                t = np.maximum(_trapezoid_time(d_la, speed_la, accel_la), _trapezoid_time(d_sa, speed_sa, accel_sa))
                np.maximum(t, t_elev, out=t)
                tied = t <= t.min() + _TIE_TIME
                best = int(candidates[np.argmin(np.where(tied, d_la + d_sa, np.inf))])
            choice[row] = best
            last = (float(la[row, best]), le[row], float(sa[row, best]), se[row])
        return choice

    def pose_for_cell(self, flat_index, previous: Pose | None = None) -> Pose | None:
        """The pose measuring one grid cell, or None if no phi_h makes it reachable.

        The single-cell form of :meth:`poses_for_cells`: without ``previous``
        the reachable candidate with the smallest phi_h, with it the one with
        the shortest move time from ``previous`` (ties: the least azimuth
        travel, then the smallest phi_h).
        """
        poses, reachable = self.poses_for_cells([int(flat_index)], previous)
        return Pose(*(float(a) for a in poses[0])) if reachable[0] else None

    # -- which cell a pose measured -----------------------------------------

    def cells_of_poses(self, poses):
        """Vectorised :meth:`cell_of_pose`: flat grid indices ``(...)`` of poses ``(..., 4)``."""
        p = _pose_array(poses)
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

    def cell_of_pose(self, pose) -> int:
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
            return int(self.cells_of_poses(pose))
        # One Pose (every MEAS the simulator answers): plain floats, the steps of cells_of_poses.
        p = pose.as_tuple()
        if not all(math.isfinite(a) for a in p):
            raise ValueError("poses must be finite (an unreachable cell's NaN pose measures nothing)")
        wi = _unit_of_arm(p[0], p[1])
        theta_h, _, theta_d, phi_d = half_diff_of_pair(wi, _unit_of_arm(p[2], p[3]))
        i = min(max(round(math.sqrt(max(theta_h, 0.0) / _HALF_PI) * N_THETA_H), 0), N_THETA_H - 1)
        if i == 0:
            theta_d = math.atan2(math.hypot(wi[0], wi[1]), wi[2])
            phi_d = math.atan2(wi[1], wi[0])
        j = min(max(round(theta_d / _HALF_PI * N_THETA_D), 0), N_THETA_D - 1)
        if phi_d < 0:
            phi_d += math.pi
        k = 0 if j == 0 else round(phi_d / math.pi * N_PHI_D) % N_PHI_D
        return (i * N_THETA_D + j) * N_PHI_D + k

    # -- what the rig can measure -------------------------------------------

    @cached_property
    def _reachability(self):
        """Per valid cell: flat index, grazing, blocked, azimuth-fails flags (computed once)."""
        flat = np.flatnonzero(geometric_valid_mask().reshape(-1))
        grazing = np.zeros(flat.size, dtype=bool)
        blocked = np.zeros(flat.size, dtype=bool)
        no_azimuth = np.zeros(flat.size, dtype=bool)
        for start in range(0, flat.size, _CHUNK):
            rows = slice(start, start + _CHUNK)
            block = flat[rows]
            _, _, azimuth_any, c = self._first_candidates(block, np.zeros((block.size, 4)))
            grazing[rows] = ~c["elevation_ok"]
            blocked[rows] = c["blocked"]
            no_azimuth[rows] = ~azimuth_any
        return flat, grazing, blocked, no_azimuth

    def reachable_mask(self):
        """Bool array ``(90, 90, 180)``: valid cells the rig can measure at some phi_h.

        Valid means :func:`gonio.reconstruction.geometry.geometric_valid_mask`
        (both directions above the horizon).  A cell is reachable when both
        elevations are within their axis limits, the arms are at least
        ``min_arm_angle`` apart and some phi_h candidate puts both azimuths
        in range -- exactly when :meth:`poses_for_cells` finds a pose.  A
        fresh copy; the computation (about a second) is cached.
        """
        flat, grazing, blocked, no_azimuth = self._reachability
        mask = np.zeros(N_CELLS, dtype=bool)
        mask[flat[~(grazing | blocked | no_azimuth)]] = True
        return mask.reshape(GRID_SHAPE)

    def unreachable_causes(self, flat_indices):
        """Why each cell cannot be measured: an object array of None (reachable) or a cause.

        The causes, in the order they are tested (the first one broken is
        given): ``"below_horizon"`` (not a valid cell,
        :func:`gonio.reconstruction.geometry.geometric_valid_mask`),
        ``"grazing"`` (an arm elevation outside its limits), ``"blocked"``
        (arms closer than ``min_arm_angle``), ``"azimuth_range"`` (no phi_h
        candidate puts both azimuths within their ranges).  The same rules
        as :meth:`reachable_mask` and :meth:`unreachable_report`, for a few
        cells a person asks about.
        """
        flat = np.asarray(flat_indices).astype(np.intp, copy=False)
        shape = flat.shape
        flat = flat.reshape(-1)
        if flat.size and (flat.min() < 0 or flat.max() >= N_CELLS):
            raise ValueError(f"cell indices must be within 0..{N_CELLS - 1}")
        out = np.full(flat.size, None, dtype=object)
        valid = geometric_valid_mask().reshape(-1)[flat]
        for start in range(0, flat.size, _CHUNK):
            rows = slice(start, start + _CHUNK)
            block = flat[rows]
            _, _, azimuth_any, c = self._first_candidates(block, np.zeros((block.size, 4)))
            cause = np.full(block.size, None, dtype=object)
            cause[~azimuth_any] = "azimuth_range"
            cause[c["blocked"]] = "blocked"
            cause[~c["elevation_ok"]] = "grazing"
            cause[~valid[rows]] = "below_horizon"
            out[rows] = cause
        return out.reshape(shape)

    def unreachable_report(self):
        """Counts of what the rig can and cannot measure, for a plan's report.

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
        _, grazing, blocked, no_azimuth = self._reachability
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

    # -- timing ---------------------------------------------------------------

    def move_times(self, poses_a, poses_b):
        """Vectorised :meth:`move_time` over poses ``(..., 4)`` (broadcasting)."""
        a, b = _pose_array(poses_a), _pose_array(poses_b)
        d = np.abs(b - a)
        t = _trapezoid_time(d, self.speeds, self.accels).max(axis=-1)
        same = np.all(d <= SAME_POSE_TOLERANCE, axis=-1)
        return np.where(same, 0.0, t + self.settle_time)

    def move_time(self, a, b) -> float:
        """Seconds from the ``MOVE`` to pose ``b`` (starting at rest at ``a``) until readings may start.

        Every axis follows its own trapezoidal speed profile
        (:func:`_trapezoid_time`: accelerate at ``accel`` to ``speed``,
        cruise, decelerate; a triangle ``2 sqrt(d / accel)`` when the
        distance is too short to reach full speed), all starting together,
        so the move lasts as long as its slowest axis, plus ``settle_time``
        (``docs/protocol.md`` section 5).  Azimuth axes do not wrap (the
        sensor's cable, the light's stops): the distance is ``|b - a|``.

        An identical pose (every axis within :data:`SAME_POSE_TOLERANCE`)
        takes 0: nothing moves, so nothing needs to settle and the host need
        not send a ``MOVE`` at all.  Any real move includes the settle time.
        """
        if not (isinstance(a, Pose) and isinstance(b, Pose)):
            return float(self.move_times(a, b))
        # Two Poses (the driver's time-out and the simulator's clock, per move): plain floats.
        d = [abs(y - x) for x, y in zip(a.as_tuple(), b.as_tuple())]
        if not all(math.isfinite(x) for x in d):
            return float(self.move_times(a, b))
        if all(x <= SAME_POSE_TOLERANCE for x in d):
            return 0.0
        return max(_scalar_trapezoid_time(x, axis.speed, axis.accel)
                   for x, axis in zip(d, self.axes)) + self.settle_time

    def move_timeout(self, a, b) -> float:
        """How long a host waits for a move to settle before ``STOP``: ``2 * move_time + 1`` s.

        Twice the model's prediction absorbs a rig a little slower than its
        data sheet; the extra second covers polling and a move of nothing
        (``docs/protocol.md`` section 5).
        """
        return 2.0 * self.move_time(a, b) + 1.0


@lru_cache(maxsize=1)
def _default_rig():
    resource = resources.files(__package__).joinpath(DEFAULT_RIG_FILE)
    return RigModel._from_text(resource.read_text(encoding="utf-8"), str(resource))
