"""The rig model: one gonioreflectometer's geometry and motion, the object the planner, driver and simulator hold.

Build one with :meth:`RigModel.default` (the reference rig, from the
packaged ``gonio/devices/default_rig.toml``), :meth:`RigModel.load` (a
lab's TOML file, checked key by key: :mod:`gonio.devices.rig_file`) or
:meth:`RigModel.from_dict` (the same structure in degrees, e.g. a variant
in a test).  Inside gonio everything is radians and seconds, except
:attr:`RigModel.home_pose_deg`, kept in the file's degrees.

A rig model answers

* whether it drives a pose and which cells it never measures
  (:mod:`gonio.devices.reach`: :meth:`~RigModel.check_pose`,
  :meth:`~RigModel.reachable_mask`, :meth:`~RigModel.unreachable_report`);
* which pose measures a grid cell (:mod:`gonio.devices.cell_poses`:
  :meth:`~RigModel.poses_for_cells`, what a plan uses);
* how long a move takes (:mod:`gonio.devices.motion`:
  :meth:`~RigModel.move_time`, and the host's timeout of a ``MOVE``,
  :meth:`~RigModel.move_timeout`);
* which cell a pose measured (:mod:`gonio.devices.kinematics`:
  :meth:`~RigModel.cell_of_pose`, the same for every rig).

Poses are :class:`gonio.devices.base.Pose` values, or for the vectorised
methods float arrays ``(..., 4)`` in the order of
:data:`gonio.devices.base.AXES`.

Examples
--------
>>> from gonio.devices.base import Pose
>>> from gonio.devices.rig_model import RigModel
>>> rig = RigModel.default()
>>> home = Pose.from_degrees(*rig.home_pose_deg)
>>> cell = 40 * 90 * 180 + 30 * 180 + 50
>>> rig.cell_of_pose(rig.pose_for_cell(cell, previous=home)) == cell
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from . import cell_poses, kinematics, motion, reach, rig_file
from .base import AXES, Pose
from .rig_file import Axis
from .sensor import SensorModel

__all__ = ["RigModel"]


@dataclass(frozen=True)
class RigModel:
    """Geometry and motion of one gonioreflectometer (radians, seconds).

    Build one with :meth:`default`, :meth:`load` or :meth:`from_dict`; all
    three validate.  Instances are immutable and cache their reachability
    map, so share them.

    Collision rules (:meth:`check_pose`): an axis outside its travel limits is
    ``RANGE``; light and sensor directions closer than ``min_arm_angle`` are
    ``BLOCKED`` (the sensor head shadows the light near retro-reflection).
    No other rule: the two arms are on separate azimuth stages and the
    elevation limits keep them above the sample.

    ``home_pose_deg`` is where ``HOME`` parks the arms (degrees, in the
    order of ``AXES``): the simulator boots and homes there, and a plan's
    time estimate starts there.
    """

    axes: tuple[Axis, Axis, Axis, Axis]
    settle_time: float
    min_arm_angle: float
    azimuth_step: float
    home_pose_deg: tuple[float, float, float, float]
    name: str = "rig"
    #: The sensor's noise figures (the rig file's ``[sensor]`` table), for each reading's uncertainty.
    sensor: SensorModel = field(default_factory=SensorModel.default)
    source: str = field(default="<dict>", compare=False)

    # -- construction ------------------------------------------------------

    @classmethod
    def from_dict(cls, data, source="<dict>"):
        """A rig from the TOML structure (degrees, seconds), validated by :func:`gonio.devices.rig_file.rig_fields`.

        Raises :class:`gonio.devices.rig_file.RigConfigError` naming
        ``source`` and the key.  ``home`` may be missing (a plan's rig):
        then it is the reference rig's home pose.
        """
        return cls(**rig_file.rig_fields(data, source))

    @classmethod
    def load(cls, path):
        """The rig described by the TOML file at ``path`` (validated, every key but ``name`` required)."""
        return cls(**rig_file.read_rig_file(path))

    @classmethod
    def default(cls):
        """The reference rig, from the packaged ``default_rig.toml`` (loaded once, shared)."""
        return _default_rig(cls)

    def as_dict(self):
        """The TOML structure of this rig, in degrees (``from_dict(as_dict())`` gives it back)."""
        return rig_file.rig_as_dict(self)

    def axis(self, name):
        """The :class:`~gonio.devices.rig_file.Axis` called ``name`` (one of :data:`gonio.devices.base.AXES`)."""
        return self.axes[AXES.index(name)]

    @property
    def home_pose(self) -> Pose:
        """:attr:`home_pose_deg` as a :class:`Pose` (radians)."""
        return Pose(*(math.radians(a) for a in self.home_pose_deg))

    @cached_property
    def lower(self):
        """Lower travel limits, array ``(4,)`` in the order of ``AXES`` (radians)."""
        return np.array([a.minimum for a in self.axes])

    @cached_property
    def upper(self):
        """Upper travel limits, array ``(4,)`` (radians)."""
        return np.array([a.maximum for a in self.axes])

    @cached_property
    def limits(self):
        """``((minimum, maximum), ...)`` of the four axes in plain floats (radians), for one-pose checks."""
        return tuple((float(a.minimum), float(a.maximum)) for a in self.axes)

    @cached_property
    def speeds(self):
        return np.array([a.speed for a in self.axes])

    @cached_property
    def accels(self):
        return np.array([a.accel for a in self.axes])

    @cached_property
    def phi_h_candidates(self):
        """Half-vector azimuths the planner tries: multiples of ``azimuth_step`` in ``[0, 2 pi)``."""
        return reach.phi_h_candidates(self.azimuth_step)

    # -- can the rig drive a pose (gonio.devices.reach), which pose measures a cell (gonio.devices.cell_poses)

    def check_pose(self, pose) -> str | None:
        """``"RANGE"``, ``"BLOCKED"`` or None (drivable): :func:`gonio.devices.reach.check_pose`."""
        return reach.check_pose(self, pose)

    def check_poses(self, poses):
        """Vectorised :meth:`check_pose` (:func:`gonio.devices.reach.check_poses`)."""
        return reach.check_poses(self, poses)

    def poses_for_cells(self, flat_indices, previous=None, chain=False):
        """``(poses, reachable)`` measuring grid cells: :func:`gonio.devices.cell_poses.poses_for_cells`."""
        return cell_poses.poses_for_cells(self, flat_indices, previous, chain)

    def pose_for_cell(self, flat_index, previous: Pose | None = None) -> Pose | None:
        """The pose measuring one cell, or None: :func:`gonio.devices.cell_poses.pose_for_cell`."""
        return cell_poses.pose_for_cell(self, flat_index, previous)

    # -- what the rig can measure (gonio.devices.reach) -----------------------

    @cached_property
    def _reachability(self):
        return reach.reachability(self)

    def reachable_mask(self):
        """Bool ``(90, 90, 180)`` of the valid cells the rig measures: :func:`gonio.devices.reach.reachable_mask`.

        A fresh copy; the computation (about a second) is cached.
        """
        return reach.reachable_mask(self._reachability)

    def unreachable_causes(self, flat_indices):
        """Why each cell cannot be measured: :func:`gonio.devices.reach.unreachable_causes`."""
        return reach.unreachable_causes(self, flat_indices)

    def unreachable_report(self):
        """Counts of the cells the rig can and cannot measure: :func:`gonio.devices.reach.unreachable_report`."""
        return reach.unreachable_report(self._reachability)

    # -- which cell a pose measured (gonio.devices.kinematics) -----------------

    def cells_of_poses(self, poses):
        """Flat grid indices of poses ``(..., 4)``: :func:`gonio.devices.kinematics.cells_of_poses`."""
        return kinematics.cells_of_poses(poses)

    def cell_of_pose(self, pose) -> int:
        """Flat grid index of the grid point nearest to a pose: :func:`gonio.devices.kinematics.cell_of_pose`."""
        return kinematics.cell_of_pose(pose)

    # -- timing (gonio.devices.motion) ----------------------------------------

    def move_times(self, poses_a, poses_b):
        """Vectorised :meth:`move_time` (:func:`gonio.devices.motion.move_times`)."""
        return motion.move_times(self, poses_a, poses_b)

    def move_time(self, a, b) -> float:
        """Seconds from the ``MOVE`` to ``b`` (from rest at ``a``) until readings may start.

        Every axis on its trapezoidal profile, the slowest one plus the
        settle time; 0 for no move (:func:`gonio.devices.motion.move_time`).
        """
        return motion.move_time(self, a, b)

    def move_timeout(self, a, b) -> float:
        """How long a host waits for a move before ``STOP``: :func:`gonio.devices.motion.move_timeout`."""
        return motion.move_timeout(self, a, b)


@lru_cache(maxsize=1)
def _default_rig(cls):
    return cls(**rig_file.default_rig_fields())
