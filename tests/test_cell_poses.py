"""Tests of gonio.devices.cell_poses: the pose measuring each cell (the choice of phi_h, alone or chained)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.devices.base import Pose
from gonio.devices.kinematics import pose_of_directions, poses_of_directions
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask, io_from_half_diff
from gonio.reconstruction.grid import cell_angles

from rig_support import flat


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


# -- choosing phi_h ----------------------------------------------------------------------------------


def test_pose_for_cell_without_previous_takes_the_smallest_phi_h(rig):
    cell = flat(40, 30, 50)
    pose = rig.pose_for_cell(cell)
    th, td, pd = cell_angles(cell)
    wi, wo = io_from_half_diff(th, 0.0, td, pd)
    assert pose.as_tuple() == pytest.approx(pose_of_directions(wi, wo).as_tuple(), abs=1e-12)


def test_pose_for_cell_minimises_travel_from_previous(rig):
    cell = flat(40, 30, 50)
    th, td, pd = cell_angles(cell)
    phi = rig.phi_h_candidates
    wi, wo = io_from_half_diff(th, phi, td, pd)
    candidates = poses_of_directions(wi, wo)
    ok = rig.check_poses(candidates) == None  # noqa: E711
    assert ok.sum() > 10
    # the previous pose is one of the candidates, far from phi_h = 0: it must be chosen (no move)
    previous = Pose(*candidates[30])
    assert ok[30]
    chosen = rig.pose_for_cell(cell, previous)
    assert chosen.as_tuple() == pytest.approx(previous.as_tuple(), abs=1e-12)
    assert rig.move_time(previous, chosen) == pytest.approx(0.0, abs=1e-5)
    # from an arbitrary pose, the chosen one is the quickest of the reachable candidates
    start = Pose.from_degrees(100, 20, -120, 60)
    chosen = rig.pose_for_cell(cell, start)
    times = rig.move_times(np.array(start.as_tuple()), candidates[ok])
    assert rig.move_time(start, chosen) == pytest.approx(times.min())
    assert rig.move_time(start, chosen) < rig.move_time(start, rig.pose_for_cell(cell))
    assert rig.cell_of_pose(chosen) == cell
    # where an elevation axis is the slowest many candidates tie: the least azimuth travel wins
    far = Pose(previous.light_azimuth + 0.01, 0.0, previous.sensor_azimuth - 0.01, 1.3)
    chosen = rig.pose_for_cell(cell, far)
    assert (chosen.light_azimuth, chosen.sensor_azimuth) == pytest.approx(
        (previous.light_azimuth, previous.sensor_azimuth), abs=1e-12)
    assert rig.move_time(far, chosen) == pytest.approx(rig.move_times(np.array(far.as_tuple()), candidates[ok]).min())


def test_arm_at_the_normal_keeps_the_previous_azimuth(rig):
    cell = flat(30, 10, 0)  # theta_h = theta_d = 10 degrees in the plane: the sensor straight above
    previous = Pose(0.4, 0.5, 1.0, 0.5)
    pose = rig.pose_for_cell(cell, previous)
    assert pose.sensor_elevation == pytest.approx(0.0, abs=1e-7)
    assert pose.sensor_azimuth == 1.0
    assert rig.cell_of_pose(pose) == cell


def test_vectorised_planner_agrees_with_single_cells_and_chains(rig):
    reachable = np.flatnonzero(rig.reachable_mask())
    rng = np.random.default_rng(11)
    cells = reachable[rng.choice(reachable.size, 400, replace=False)]
    start = Pose.from_degrees(0, 10, 90, 10)
    poses, ok = rig.poses_for_cells(cells, previous=start)
    assert ok.all()
    for n in (0, 17, 399):
        assert poses[n] == pytest.approx(rig.pose_for_cell(int(cells[n]), start).as_tuple())
    chained, ok = rig.poses_for_cells(cells, previous=start, chain=True)
    assert ok.all()
    assert np.array_equal(rig.cells_of_poses(chained), cells)
    assert chained[0] == pytest.approx(poses[0])
    for n in (1, 200, 399):  # each step is the quickest from the step before
        assert chained[n] == pytest.approx(rig.pose_for_cell(int(cells[n]), Pose(*chained[n - 1])).as_tuple())
    independent, _ = rig.poses_for_cells(cells)
    assert rig.move_times(chained[:-1], chained[1:]).sum() < rig.move_times(independent[:-1], independent[1:]).sum()


def test_a_rig_with_another_azimuth_range_plans_inside_it(rig):
    other = rig.as_dict()
    other["axes"]["sensor_azimuth"].update(min=0.0, max=300.0)
    other["axes"]["light_azimuth"].update(min=-40.0, max=320.0)
    other = RigModel.from_dict(other)
    valid_flat = np.flatnonzero(geometric_valid_mask())
    cells = valid_flat[np.random.default_rng(5).choice(valid_flat.size, 5000, replace=False)]
    poses, ok = other.poses_for_cells(cells)
    assert ok.sum() > 3000
    assert np.all(other.check_poses(poses[ok]) == None)  # noqa: E711
    assert np.array_equal(other.cells_of_poses(poses[ok]), cells[ok])
    assert (poses[ok][:, 2] > math.pi).any()  # used the part of the range beyond 180 degrees
