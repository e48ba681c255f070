"""Tests of gonio.devices.rig_model: the RigModel object (construction, identity, the home pose, caching)."""

from __future__ import annotations

import math
from importlib import resources

import numpy as np
import pytest

from gonio.devices.base import Pose
from gonio.devices.rig_model import RigModel


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


def test_equal_rigs_are_equal_and_hash_alike_wherever_they_come_from(rig):
    copy = RigModel.from_dict(rig.as_dict(), source="somewhere else")
    assert copy == rig and hash(copy) == hash(rig)  # the source is not part of the rig
    assert copy.source == "somewhere else"
    with resources.as_file(resources.files("gonio.devices").joinpath("default_rig.toml")) as path:
        assert RigModel.load(path).source == str(path)
    assert RigModel.default() is rig


def test_home_pose_in_degrees_and_as_a_pose(rig):
    assert rig.home_pose_deg == (0.0, 0.0, 0.0, 30.0)
    assert rig.home_pose == Pose(0.0, 0.0, 0.0, math.radians(30.0))
    assert rig.check_pose(rig.home_pose) is None
    data = rig.as_dict()
    data["home"] = [10.0, 20.0, -30.0, 40.0]
    other = RigModel.from_dict(data)
    assert other.home_pose == Pose.from_degrees(10, 20, -30, 40)
    assert other.as_dict()["home"] == [10.0, 20.0, -30.0, 40.0]


def test_limits_arrays_and_plain_floats_agree(rig):
    assert rig.limits == tuple(zip(rig.lower.tolist(), rig.upper.tolist()))
    assert all(isinstance(x, float) for pair in rig.limits for x in pair)
    assert rig.speeds.tolist() == [a.speed for a in rig.axes]
    assert rig.accels.tolist() == [a.accel for a in rig.axes]
    assert rig.axis("sensor_azimuth") is rig.axes[2]


def test_reachable_mask_is_a_fresh_copy_of_the_cached_map(rig):
    mask = rig.reachable_mask()
    mask[:] = False
    again = rig.reachable_mask()
    assert again.any() and not np.shares_memory(mask, again)
    assert int(again.sum()) == rig.unreachable_report()["reachable"]
