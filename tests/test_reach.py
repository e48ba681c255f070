"""Tests of gonio.devices.reach: which poses the rig drives, which pose measures a cell, which cells it cannot."""

from __future__ import annotations

import numpy as np
import pytest

from gonio.devices import reach
from gonio.devices.base import Pose
from gonio.devices.kinematics import arm_angle, directions_of_poses, poses_of_directions
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import cell_of_directions, geometric_valid_mask, io_from_half_diff
from gonio.reconstruction.grid import GRID_SHAPE, cell_angles

from rig_support import DEG, flat, pose_sample


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


@pytest.fixture(scope="module")
def whole_grid(rig):
    """Poses of every valid cell, planned in one vectorised call (the expensive part, shared)."""
    valid_flat = np.flatnonzero(geometric_valid_mask())
    poses, reachable = rig.poses_for_cells(valid_flat)
    return valid_flat, poses, reachable


def brute_force_reachable(rig, cells, tolerance=1e-9):
    """Reachability by trying every phi_h candidate with the plain formulas, cell by candidate.

    Directions come from ``io_from_half_diff`` at the actual phi_h (not the
    planner's rotation shortcut), poses from ``poses_of_directions``, and the
    limits are checked with a tolerance standing in for the planner's snapping.
    """
    th, td, pd = cell_angles(cells)
    phi = np.arange(0, 360, 5) * DEG
    wi, wo = io_from_half_diff(th[:, None], phi[None, :], td[:, None], pd[:, None])
    poses = poses_of_directions(wi, wo)
    in_range = np.all((poses >= rig.lower - tolerance) & (poses <= rig.upper + tolerance), axis=-1)
    apart = arm_angle(poses) >= rig.min_arm_angle
    return np.any(in_range & apart, axis=1)


# -- check_pose --------------------------------------------------------------------------------------


@pytest.mark.parametrize("degrees, expected", [
    ((0, 30, 150, 30), None),
    ((180, 80, -150, 80), None),       # every limit, ends included
    ((0, 30, 0, 36), None),            # 6 degrees apart
    ((0, 85, 100, 30), "RANGE"),       # light too low
    ((0, 30, 160, 30), "RANGE"),       # sensor azimuth beyond the cable wrap
    ((0, 30, -151, 30), "RANGE"),
    ((190, 30, 0, 30), "RANGE"),
    ((0, -1, 0, 30), "RANGE"),         # elevation below 0
    ((0, 30, 0, 32), "BLOCKED"),       # 2 degrees apart
    ((0, 30, 0, 30), "BLOCKED"),       # retro-reflection: the sensor in front of the light
    ((10, 0, 100, 3), "BLOCKED"),      # both near the normal, 3 degrees apart
    ((0, 30, 3, 30), "BLOCKED"),       # same elevation, 1.5 degrees apart in azimuth
    ((0, 85, 0, 85.5), "RANGE"),       # both broken: RANGE first, as the firmware
])
def test_check_pose(rig, degrees, expected):
    assert rig.check_pose(Pose.from_degrees(*degrees)) == expected


def test_check_pose_nan_is_range_and_vectorised_agrees(rig):
    assert rig.check_pose(Pose(float("nan"), 0.3, 0.0, 0.3)) == "RANGE"
    poses = np.radians([[0, 30, 150, 30], [0, 85, 100, 30], [0, 30, 0, 32]])
    assert rig.check_poses(poses).tolist() == [None, "RANGE", "BLOCKED"]


def test_one_pose_check_pose_agrees_with_the_vectorised_form(rig):
    """check_pose of a Pose takes a plain-float path (every MOVE the simulator answers); it must give what the
    array form gives, at the degenerate points too."""
    every = pose_sample(rig)
    assert [rig.check_pose(Pose(*map(float, row))) for row in every] == rig.check_poses(every).tolist()
    assert rig.check_pose(Pose(0.0, float("inf"), 0.0, 0.3)) == "RANGE"
    assert rig.check_pose(every[0]) == rig.check_poses(every[:1])[0]  # an array takes the array path


# -- the whole grid ----------------------------------------------------------------------------------


def test_round_trip_cell_pose_cell_over_the_whole_grid(rig, whole_grid):
    valid_flat, poses, reachable = whole_grid
    mask = rig.reachable_mask()
    assert mask.shape == GRID_SHAPE
    assert not mask[~geometric_valid_mask()].any()
    assert np.array_equal(reachable, mask.reshape(-1)[valid_flat])
    reached = valid_flat[reachable]
    p = poses[reachable]
    assert np.all(np.isfinite(p)) and np.all(np.isnan(poses[~reachable]))
    assert np.array_equal(rig.cells_of_poses(p), reached)
    # every planned pose is one the rig accepts, strictly
    assert np.all(rig.check_poses(p) == None)  # noqa: E711  (object array)
    # the official reader's floor would misattribute most of them (why cell_of_pose rounds)
    wi, wo = directions_of_poses(p)
    assert np.mean(cell_of_directions(wi, wo) != reached) > 0.5


def test_unreachable_cells_fail_for_every_phi_h(rig, whole_grid):
    valid_flat, _, reachable = whole_grid
    rng = np.random.default_rng(7)
    sample = rng.choice(valid_flat.size, 3000, replace=False)
    # plus the poles and the edges, where the conventions bite
    extra = np.flatnonzero(np.isin(valid_flat, [flat(0, j, k) for j in (3, 40, 79, 80, 81) for k in (0, 20, 90, 170)]
                                   + [flat(i, j, 0) for i in (84, 85, 86) for j in (2, 3, 4)]))
    sample = np.concatenate([sample, extra])
    assert np.array_equal(brute_force_reachable(rig, valid_flat[sample]), reachable[sample])


@pytest.mark.parametrize("light, sensor", [((-180.0, 180.0), (-150.0, 150.0)), ((0.0, 360.0), (-60.0, 60.0)),
                                           ((-90.0, 90.0), (10.0, 120.0)), ((-30.0, 30.0), (-30.0, 30.0))])
def test_first_reachable_phi_h_is_the_argmax_over_every_candidate(rig, light, sensor):
    """Without a previous pose only phi_h = 0 is tried first and the other candidates where it fails (the
    full-grid estimate's speed-up): the poses and the causes must be those of trying every candidate."""
    d = rig.as_dict()
    d["axes"]["light_azimuth"].update(min=light[0], max=light[1])
    d["axes"]["sensor_azimuth"].update(min=sensor[0], max=sensor[1])
    d["home"] = [light[0], 0.0, sensor[0], 30.0]  # within the ranges
    model = RigModel.from_dict(d)
    valid = np.flatnonzero(geometric_valid_mask())
    cells = np.concatenate([np.random.default_rng(2).choice(valid, 20000, replace=False), valid[:2000]])
    c = reach.candidates(model, cells, np.zeros((cells.size, 4)))
    ok = c["azimuth_ok"] & (c["elevation_ok"] & ~c["blocked"])[:, None]
    choice, rows = np.argmax(ok, axis=1), np.arange(cells.size)
    expected = np.stack([c["la"][rows, choice], c["le"], c["sa"][rows, choice], c["se"]], axis=-1)
    expected[~ok.any(axis=1)] = np.nan
    poses, reachable = model.poses_for_cells(cells)
    assert np.array_equal(poses, expected, equal_nan=True)
    assert np.array_equal(reachable, ok.any(axis=1))
    causes = np.full(cells.size, None, dtype=object)
    causes[~c["azimuth_ok"].any(axis=1)] = "azimuth_range"
    causes[c["blocked"]] = "blocked"
    causes[~c["elevation_ok"]] = "grazing"
    assert model.unreachable_causes(cells).tolist() == causes.tolist()


def test_an_unreachable_example_of_each_cause(rig):
    grazing = flat(0, 85, 0)     # theta_h = 0, theta_d = 85: both arms at 85 degrees
    blocked = flat(30, 1, 90)    # theta_d = 1 degree: arms 2 degrees apart
    fine = flat(30, 30, 0)       # theta_h = 10, theta_d = 30, in the plane
    below = flat(89, 89, 0)
    for cell in (grazing, blocked):
        assert rig.pose_for_cell(cell) is None
    assert rig.unreachable_causes([grazing, blocked, fine, below]).tolist() == [
        "grazing", "blocked", None, "below_horizon"]
    # the default rig's azimuth ranges never decide (the light turns fully), so the third
    # cause needs a rig whose arms both keep to a narrow azimuth range: the in-plane cell
    # `fine` has the arms 180 degrees apart in azimuth for every phi_h.
    narrow = rig.as_dict()
    narrow["axes"]["light_azimuth"].update(min=0.0, max=20.0)
    narrow["axes"]["sensor_azimuth"].update(min=0.0, max=20.0)
    narrow = RigModel.from_dict(narrow)
    assert narrow.pose_for_cell(fine) is None
    assert narrow.unreachable_causes([fine]).tolist() == ["azimuth_range"]
    assert not brute_force_reachable(narrow, np.array([fine]))[0]


def test_unreachable_report_adds_up(rig):
    report = rig.unreachable_report()
    assert report["valid"] == int(geometric_valid_mask().sum())
    assert report["reachable"] == int(rig.reachable_mask().sum())
    assert report["reachable"] + report["unreachable"] == report["valid"]
    assert report["grazing"] + report["blocked"] + report["azimuth_range"] == report["unreachable"]
    # theta_d < 2.5 degrees is blocked: the j = 0, 1, 2 slices of the grid, less what is grazing anyway
    j_small = geometric_valid_mask()[:, :3].sum()
    assert report["blocked"] + report["grazing_and_blocked"] == j_small
    assert report["azimuth_range"] == 0
