"""Reading and checking a rig geometry file: the TOML a person edits, in degrees and seconds.

The reference rig's file is packaged as ``gonio/devices/default_rig.toml``
(its comments document every key); a lab with another rig copies it, edits
the numbers and loads it with :meth:`gonio.devices.rig_model.RigModel.load`.
This module turns such a file, or the same structure as a dict, into the
fields of a :class:`~gonio.devices.rig_model.RigModel` (radians inside,
except :attr:`home_pose_deg`, which stays in the file's degrees), checking
every key: a missing, unknown or misspelt key, a value of the wrong type or
out of range is a :class:`RigConfigError` naming the file and the key.
:func:`rig_as_dict` writes the structure back.

The ``home`` pose (where ``HOME`` parks the arms, in the order of
:data:`gonio.devices.base.AXES`) is required in a file and, where given,
must lie within the axes' limits.  A dict may leave it out: a plan file
keeps its home pose beside the rig (``home_pose_deg``) and embeds the rig
without one, and plans written before the key existed must still load.
Such a dict gets the reference rig's home pose, unchecked, as every rig
had before the key existed (a rig whose ranges exclude it still loads).

The optional ``[ophyd]`` table says how to reach the rig through ophyd-async
devices (:mod:`gonio.devices.ophyd_rig`, ``gonio acquire --device
ophyd:RIG.toml``); the geometry ignores it, that module checks it.

The optional ``[sensor]`` table gives the sensor's noise figures
(``read_noise``, ``electrons_per_count``; ``docs/sensor.md``) from which
each reading's uncertainty is computed; left out, a rig has the
simulator's documented sensor.

Examples
--------
>>> from gonio.devices.rig_file import default_rig_fields
>>> default_rig_fields()["home_pose_deg"]
(0.0, 0.0, 0.0, 30.0)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

from ..errors import GonioError
from ..files import read_text
from .base import AXES
from .motion import trapezoid_time_scalar
from .sensor import SensorError, SensorModel

__all__ = [
    "Axis",
    "DEFAULT_RIG_FILE",
    "RigConfigError",
    "default_rig_fields",
    "read_rig_file",
    "rig_as_dict",
    "rig_fields",
    "rig_fields_of_text",
]

#: Name of the reference rig's geometry file inside the ``gonio.devices`` package.
DEFAULT_RIG_FILE = "default_rig.toml"

# ``ophyd``: how gonio reaches the rig through ophyd-async (gonio.devices.ophyd_rig checks that table; the
# geometry ignores it).
_TOP_KEYS = ("name", "settle_time", "min_arm_angle", "azimuth_step", "home", "axes", "sensor", "ophyd")
_AXIS_KEYS = ("min", "max", "speed", "accel")
#: Bounds of the values a rig file may give: a larger or smaller value is a typo (or an attack), and
#: the planner's memory and the simulator's sleeps grow with them.
MAX_SETTLE_S = 60.0
MAX_PHI_H_CANDIDATES = 3600  # azimuth_step >= 0.1 degree: the planner holds (cells x candidates) arrays
SPEED_RANGE = (0.01, 100_000.0)  # degrees per second
ACCEL_RANGE = (0.01, 10_000_000.0)  # degrees per second squared
MAX_FILE_BYTES = 2 ** 20
_HOME_ACCEPTED = f"four angles in degrees [{', '.join(AXES)}], each within its axis' limits"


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
        """Seconds to travel ``distance`` radians from rest to rest (:mod:`gonio.devices.motion`'s profile)."""
        return trapezoid_time_scalar(abs(float(distance)), self.speed, self.accel)


# ---------------------------------------------------------------------------
# Checks of single values (degrees, as in the file)


def _finite(source, value, dotted, accepted):
    """``value`` as a finite float, or RigConfigError naming ``dotted`` and ``accepted``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise RigConfigError(source, dotted, f"expected {accepted}, got {type(value).__name__} {shown}")
    if isinstance(value, int) and abs(value) > 1e15:  # 10**400 is not even a float
        raise RigConfigError(source, dotted, f"expected {accepted}, got an integer of {len(str(abs(value)))} digits")
    value = float(value)
    if not math.isfinite(value):
        raise RigConfigError(source, dotted, f"expected {accepted}, got {value!r}")
    return value


def _number(source, table, key, dotted, accepted):
    """``table[key]`` as a finite float, or RigConfigError naming ``dotted`` and ``accepted``."""
    if key not in table:
        raise RigConfigError(source, dotted, f"missing; expected {accepted}")
    return _finite(source, table[key], dotted, accepted)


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
    accepted = "a positive number of degrees per second, {:g}..{:g}".format(*SPEED_RANGE)
    speed = _number(source, table, "speed", f"{dotted}.speed", accepted)
    if not SPEED_RANGE[0] <= speed <= SPEED_RANGE[1]:
        raise RigConfigError(source, f"{dotted}.speed", f"expected {accepted}, got {speed:g}")
    accepted = "a positive number of degrees per second squared, {:g}..{:g}".format(*ACCEL_RANGE)
    accel = _number(source, table, "accel", f"{dotted}.accel", accepted)
    if not ACCEL_RANGE[0] <= accel <= ACCEL_RANGE[1]:
        raise RigConfigError(source, f"{dotted}.accel", f"expected {accepted}, got {accel:g}")
    return Axis(name, math.radians(lo), math.radians(hi), math.radians(speed), math.radians(accel))


def _home_from_dict(source, data, axes, required):
    """The ``home`` pose in degrees (tuple of 4 floats), checked against the axes' limits."""
    if "home" not in data:
        if required:
            raise RigConfigError(source, "home", f"missing; expected {_HOME_ACCEPTED}")
        return default_rig_fields()["home_pose_deg"]
    home = data["home"]
    if not isinstance(home, (list, tuple)) or len(home) != len(AXES):
        raise RigConfigError(source, "home", f"expected {_HOME_ACCEPTED}, got {type(home).__name__} {home!r}")
    angles = tuple(_finite(source, a, f"home[{i}]", "a number of degrees") for i, a in enumerate(home))
    for i, (angle, axis) in enumerate(zip(angles, axes)):
        if not axis.contains(math.radians(angle)):
            raise RigConfigError(source, f"home[{i}]", f"{axis.name} {angle:g} is outside the axis' limits "
                                                       f"{math.degrees(axis.minimum):g}..{math.degrees(axis.maximum):g}")
    return angles


# ---------------------------------------------------------------------------
# Whole rigs


def rig_fields(data, source="<dict>", home_required=False):
    """The fields of a :class:`~gonio.devices.rig_model.RigModel` from the TOML structure (degrees, seconds).

    Raises :class:`RigConfigError` naming ``source`` and the key for a
    missing or unknown key, a value of the wrong type, a limit outside the
    accepted span, ``min >= max``, a speed or acceleration that is not
    within :data:`SPEED_RANGE` / :data:`ACCEL_RANGE`, a settle time outside
    0..:data:`MAX_SETTLE_S`, ``min_arm_angle`` outside 0..180, an
    ``azimuth_step`` that does not divide 180 or gives more than
    :data:`MAX_PHI_H_CANDIDATES` phi_h candidates, or a ``home`` that is not
    four angles within the axes' limits (missing: an error with
    ``home_required``, else the reference rig's home pose, unchecked), or a
    ``sensor`` table that :meth:`SensorModel.from_dict
    <gonio.devices.sensor.SensorModel.from_dict>` refuses (missing: the
    simulator's sensor, :meth:`SensorModel.default
    <gonio.devices.sensor.SensorModel.default>`).
    """
    data = _table(source, data, "", _TOP_KEYS)
    name = data.get("name", "rig")
    if not isinstance(name, str):
        raise RigConfigError(source, "name", f"expected a string, got {type(name).__name__} {name!r}")
    accepted = f"a number of seconds in 0..{MAX_SETTLE_S:g}"
    settle = _number(source, data, "settle_time", "settle_time", accepted)
    if not 0 <= settle <= MAX_SETTLE_S:
        raise RigConfigError(source, "settle_time", f"expected {accepted}, got {settle:g}")
    accepted = "a number of degrees >= 0 and below 180"
    arm = _number(source, data, "min_arm_angle", "min_arm_angle", accepted)
    if not 0 <= arm < 180:
        raise RigConfigError(source, "min_arm_angle", f"expected {accepted}, got {arm:g}")
    accepted = "a positive number of degrees that divides 180 (e.g. 1, 2.5, 5, 10)"
    step = _number(source, data, "azimuth_step", "azimuth_step", accepted)
    if not (0 < step <= 180 and abs(180 / step - round(180 / step)) < 1e-9):
        raise RigConfigError(source, "azimuth_step", f"expected {accepted}, got {step:g}")
    candidates = round(360 / step)
    if candidates > MAX_PHI_H_CANDIDATES:
        raise RigConfigError(source, "azimuth_step",
                             f"azimuth_step {step:g} gives {candidates:,} phi_h candidates per cell, more than the "
                             f"planner's arrays can hold; at most {MAX_PHI_H_CANDIDATES:,} (azimuth_step >= "
                             f"{360 / MAX_PHI_H_CANDIDATES:g})")
    if "axes" not in data:
        raise RigConfigError(source, "axes", f"missing; expected tables axes.{', axes.'.join(AXES)}")
    axes_table = _table(source, data["axes"], "axes", AXES)
    for axis_name in AXES:
        if axis_name not in axes_table:
            raise RigConfigError(source, f"axes.{axis_name}",
                                 f"missing; expected a table with keys {', '.join(_AXIS_KEYS)}")
    axes = tuple(_axis_from_dict(source, n, axes_table[n]) for n in AXES)
    home = _home_from_dict(source, data, axes, home_required)
    return {"axes": axes, "settle_time": settle, "min_arm_angle": math.radians(arm),
            "azimuth_step": math.radians(step), "home_pose_deg": home, "name": name,
            "sensor": _sensor_from_dict(source, data), "source": str(source)}


def _sensor_from_dict(source, data):
    """The ``[sensor]`` table as a :class:`~gonio.devices.sensor.SensorModel` (missing: the simulator's)."""
    if "sensor" not in data:
        return SensorModel.default()
    try:
        return SensorModel.from_dict(data["sensor"])
    except SensorError as error:
        raise RigConfigError(source, f"sensor.{error.key}" if error.key else "sensor", error.detail) from None


def rig_fields_of_text(text, source):
    """:func:`rig_fields` of a rig file's text (``home`` required)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise RigConfigError(source, None, f"not valid TOML ({error})") from None
    except RecursionError:
        raise RigConfigError(source, None, "nested too deeply to be a rig file (its tables are two levels "
                                           "deep)") from None
    return rig_fields(data, source, home_required=True)


def read_rig_file(path):
    """:func:`rig_fields` of the rig file at ``path``; RigConfigError if it cannot be read or is not a rig."""
    path = Path(path)
    text = read_text(path, lambda message: RigConfigError(path, None, message), max_bytes=MAX_FILE_BYTES)
    return rig_fields_of_text(text, str(path))


@lru_cache(maxsize=1)
def default_rig_fields():
    """:func:`rig_fields` of the packaged reference rig (read once; do not modify the dict)."""
    resource = resources.files(__package__).joinpath(DEFAULT_RIG_FILE)
    return rig_fields_of_text(resource.read_text(encoding="utf-8"), str(resource))


def rig_as_dict(rig):
    """The TOML structure of ``rig``, in degrees (:func:`rig_fields` of it gives the same fields back)."""
    return {
        "name": rig.name,
        "settle_time": rig.settle_time,
        "min_arm_angle": math.degrees(rig.min_arm_angle),
        "azimuth_step": math.degrees(rig.azimuth_step),
        "home": list(rig.home_pose_deg),
        "axes": {
            a.name: {"min": math.degrees(a.minimum), "max": math.degrees(a.maximum),
                     "speed": math.degrees(a.speed), "accel": math.degrees(a.accel)}
            for a in rig.axes
        },
        "sensor": rig.sensor.as_dict(),
    }
