"""Tests of gonio.devices.kinematics: arm angles <-> directions <-> grid cells (no rig limits involved)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.devices.base import Pose
from gonio.devices.kinematics import (
    arm_angle,
    arm_angle_of_pose,
    arm_direction,
    cell_of_pose,
    cells_of_poses,
    cos_theta_i,
    directions_of_poses,
    pose_of_directions,
)
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import half_diff_of_pair, io_from_half_diff

from rig_support import DEG, flat, pose_sample


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


@pytest.fixture(scope="module")
def poses(rig):
    return pose_sample(rig)


# -- poses <-> directions --------------------------------------------------------------------------


def test_pose_of_directions_and_back():
    pose = Pose.from_degrees(-120, 35, 60, 70)
    s, c = math.sin, math.cos
    wi = [s(35 * DEG) * c(-120 * DEG), s(35 * DEG) * s(-120 * DEG), c(35 * DEG)]
    wo = [s(70 * DEG) * c(60 * DEG), s(70 * DEG) * s(60 * DEG), c(70 * DEG)]
    assert pose_of_directions(wi, wo).as_tuple() == pytest.approx(pose.as_tuple(), abs=1e-12)
    for poses in (pose, np.array(pose.as_tuple()), np.array([pose.as_tuple()] * 2)):
        wi2, wo2 = directions_of_poses(poses)
        assert np.allclose(wi2, wi) and np.allclose(wo2, wo)
    assert cos_theta_i(pose) == pytest.approx(math.cos(35 * DEG))
    assert cos_theta_i(np.array([pose.as_tuple()] * 2)) == pytest.approx([math.cos(35 * DEG)] * 2)


def test_azimuth_at_the_normal_keeps_the_fallback():
    up = np.array([0.0, 0.0, 1.0])
    side = np.array([0.0, 1.0, 1.0]) / math.sqrt(2)
    pose = pose_of_directions(up, side)
    assert pose.light_azimuth == 0.0 and pose.light_elevation == 0.0
    assert pose.sensor_azimuth == pytest.approx(math.pi / 2)
    assert pose.sensor_elevation == pytest.approx(math.pi / 4)
    previous = Pose(1.25, 0.3, -0.5, 0.3)
    pose = pose_of_directions(up, up, fallback=previous)
    assert (pose.light_azimuth, pose.sensor_azimuth) == (1.25, -0.5)


def test_arm_direction_is_one_formula_for_plain_floats_and_arrays(poses):
    """One arm's direction in plain floats (the simulator's per-request path) is the array form's, bit for bit."""
    wi, wo = directions_of_poses(poses)
    one = [arm_direction(float(a), float(e)) for a, e in poses[:, 0:2]]
    assert all(isinstance(x, float) for x in one[0])
    assert np.array_equal(np.array(one), wi)
    assert np.array_equal(np.array([arm_direction(float(a), float(e)) for a, e in poses[:, 2:4]]), wo)
    assert np.allclose(np.linalg.norm(wi, axis=-1), 1.0)
    assert arm_direction(0.0, 0.0) == (0.0, 0.0, 1.0)  # elevation 0: the normal, whatever the azimuth
    assert arm_direction(math.pi / 2, math.pi / 2) == pytest.approx((0.0, 1.0, 0.0), abs=1e-15)


def test_arm_angle_of_one_pose_agrees_with_the_array_form(poses):
    one = [arm_angle_of_pose(tuple(map(float, p))) for p in poses]
    assert one == pytest.approx(arm_angle(poses).tolist(), abs=1e-15)
    assert arm_angle_of_pose(np.radians([0, 30, 0, 36]).tolist()) == pytest.approx(6 * DEG)
    assert arm_angle_of_pose(np.radians([0, 40, 180, 40]).tolist()) == pytest.approx(80 * DEG)


# -- which cell a pose measured ---------------------------------------------------------------------


def test_one_pose_cell_of_pose_agrees_with_the_vectorised_form(rig, poses):
    """cell_of_pose of a Pose takes a plain-float path (every MEAS the simulator answers); it must give what the
    array form gives, at the degenerate points too."""
    assert [cell_of_pose(Pose(*map(float, p))) for p in poses] == cells_of_poses(poses).tolist()
    assert rig.cells_of_poses(poses).tolist() == cells_of_poses(poses).tolist()
    assert cell_of_pose(poses[0]) == cells_of_poses(poses[0])  # an array of one pose takes the array path
    with pytest.raises(ValueError, match="finite"):
        cell_of_pose(Pose(float("nan"), 0.3, 0.0, 0.3))
    with pytest.raises(ValueError, match="finite"):
        cells_of_poses(np.array([[0.0, np.nan, 0.0, 0.3]]))
    with pytest.raises(ValueError, match="opposite"):  # wo = -wi: no half vector
        half_diff_of_pair((0.6, 0.0, 0.8), (-0.6, 0.0, -0.8))


def test_cell_of_pose_is_nearest_grid_point(rig):
    cells = np.array([flat(0, 40, 0), flat(0, 40, 100), flat(1, 3, 179), flat(45, 45, 0), flat(60, 20, 90),
                      flat(89, 3, 17) if rig.pose_for_cell(flat(89, 3, 17)) else flat(70, 3, 17)])
    rng = np.random.default_rng(3)
    for cell in cells:
        pose = rig.pose_for_cell(int(cell))
        assert pose is not None
        assert rig.cell_of_pose(pose) == cell
        # a small error of the arms (1e-5 rad) does not move the reading to another cell
        jitter = np.array(pose.as_tuple()) + rng.uniform(-1e-5, 1e-5, 4)
        if pose.light_elevation > 1e-4 and pose.sensor_elevation > 1e-4:
            assert rig.cell_of_pose(jitter) == cell
    # phi_d folds by reciprocity: k = 179.6 rounds to 180, which is k = 0
    th, td = (30 / 90) ** 2 * math.pi / 2, 40 * DEG
    wi, wo = io_from_half_diff(th, 0.3, td, 179.6 / 180 * math.pi)
    assert rig.cell_of_pose(pose_of_directions(wi, wo)) == flat(30, 40, 0)
    wi, wo = io_from_half_diff(th, 0.3, td, -0.3 / 180 * math.pi)
    assert rig.cell_of_pose(pose_of_directions(wi, wo)) == flat(30, 40, 0)
