"""Tests of gonio.devices.geometry: the rig model (limits, collisions, cells <-> poses, timing, config)."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from gonio.devices.base import Pose
from gonio.devices.geometry import (
    RigConfigError,
    RigModel,
    arm_angle,
    cos_theta_i,
    directions_of_poses,
    pose_of_directions,
    poses_of_directions,
)
from gonio.reconstruction.geometry import (
    cell_of_directions,
    geometric_valid_mask,
    half_diff_of_pair,
    io_from_half_diff,
)
from gonio.reconstruction.grid import GRID_SHAPE, cell_angles

DEG = math.pi / 180
DEFAULT_FILE = resources.files("gonio.devices").joinpath("default_rig.toml")


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


@pytest.fixture(scope="module")
def whole_grid(rig):
    """Poses of every valid cell, planned in one vectorised call (the expensive part, shared)."""
    valid_flat = np.flatnonzero(geometric_valid_mask())
    poses, reachable = rig.poses_for_cells(valid_flat)
    return valid_flat, poses, reachable


def flat(i, j, k):
    return int(np.ravel_multi_index((i, j, k), GRID_SHAPE))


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


# -- the default rig file --------------------------------------------------------------------------


def test_default_rig_has_the_documented_values(rig):
    d = rig.as_dict()
    assert d["name"] == "gonio reference rig"
    assert d["settle_time"] == 0.15
    assert d["min_arm_angle"] == pytest.approx(5.0)
    assert d["azimuth_step"] == pytest.approx(5.0)
    expected = {
        "light_azimuth": (-180, 180, 90, 180),
        "light_elevation": (0, 80, 60, 120),
        "sensor_azimuth": (-150, 150, 90, 180),
        "sensor_elevation": (0, 80, 60, 120),
    }
    assert list(d["axes"]) == list(expected)
    for name, values in expected.items():
        axis = d["axes"][name]
        assert (axis["min"], axis["max"], axis["speed"], axis["accel"]) == pytest.approx(values)
    # radians inside
    assert rig.axis("light_elevation").maximum == pytest.approx(80 * DEG)
    assert rig.axis("sensor_azimuth").speed == pytest.approx(90 * DEG)
    assert rig.min_arm_angle == pytest.approx(5 * DEG)
    assert len(rig.phi_h_candidates) == 72


def test_default_rig_file_is_packaged_and_loads_like_a_lab_file(rig):
    assert DEFAULT_FILE.is_file()
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "devices/*.toml" in pyproject["tool"]["setuptools"]["package-data"]["gonio"]
    with resources.as_file(DEFAULT_FILE) as path:
        assert RigModel.load(path) == rig
    assert RigModel.from_dict(rig.as_dict()) == rig
    assert RigModel.default() is rig  # loaded once


# -- bad rig files ---------------------------------------------------------------------------------


def to_toml(data):
    """A tiny TOML writer for the rig structure (top-level scalars, then [axes.<name>] tables)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for key, table in data.items():
        if not isinstance(table, dict):
            continue
        nested = {k: v for k, v in table.items() if isinstance(v, dict)}
        flat_items = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if flat_items or not nested:
            lines.append(f"[{key}]")
            lines += [f"{k} = {value(v)}" for k, v in flat_items.items()]
        for name, sub in nested.items():
            lines.append(f"[{key}.{name}]")
            lines += [f"{k} = {value(v)}" for k, v in sub.items()]
    return "\n".join(lines) + "\n"


def edit(path, value):
    """A function that sets (``value``) or deletes (``value is DELETE``) the dotted ``path`` of a rig dict."""

    def apply(data):
        *parents, last = path.split(".")
        table = data
        for p in parents:
            table = table[p]
        if value is DELETE:
            del table[last]
        else:
            table[last] = value
        return data

    return apply


DELETE = object()

BAD_CASES = [
    # (edit, key the message must name)
    (edit("settle_time", DELETE), "settle_time"),
    (edit("min_arm_angle", DELETE), "min_arm_angle"),
    (edit("azimuth_step", DELETE), "azimuth_step"),
    (edit("axes", DELETE), "axes"),
    (edit("axes.sensor_azimuth", DELETE), "axes.sensor_azimuth"),
    (edit("axes.light_elevation.accel", DELETE), "axes.light_elevation.accel"),
    (edit("axes.light_azimuth.min", DELETE), "axes.light_azimuth.min"),
    (edit("settle_time", "fast"), "settle_time"),
    (edit("name", 3), "name"),
    (edit("axes.light_azimuth.min", True), "axes.light_azimuth.min"),
    (edit("axes.sensor_elevation.speed", [1, 2]), "axes.sensor_elevation.speed"),
    (edit("axes.light_elevation", 5), "axes.light_elevation"),
    (edit("axes.light_elevation.min", 80.0), "axes.light_elevation.min"),  # min == max
    (edit("axes.sensor_azimuth.min", 160.0), "axes.sensor_azimuth.min"),   # min > max
    (edit("axes.sensor_azimuth.speed", -90.0), "axes.sensor_azimuth.speed"),
    (edit("axes.light_azimuth.speed", 0), "axes.light_azimuth.speed"),
    (edit("axes.light_elevation.accel", -1.0), "axes.light_elevation.accel"),
    (edit("axes.light_elevation.max", 120.0), "axes.light_elevation.max"),
    (edit("axes.sensor_elevation.min", -5.0), "axes.sensor_elevation.min"),
    (edit("axes.light_azimuth.min", -400.0), "axes.light_azimuth.min"),
    (edit("settle_time", -0.1), "settle_time"),
    (edit("min_arm_angle", -1.0), "min_arm_angle"),
    (edit("min_arm_angle", 180.0), "min_arm_angle"),
    (edit("azimuth_step", 7.0), "azimuth_step"),
    (edit("azimuth_step", 0.0), "azimuth_step"),
    (edit("colour", "blue"), "colour"),
    (edit("axes.light_azimuth.sped", 90.0), "axes.light_azimuth.sped"),
    (edit("axes.turntable", {"min": 0.0, "max": 1.0, "speed": 1.0, "accel": 1.0}), "axes.turntable"),
]


@pytest.mark.parametrize("mutate, key", BAD_CASES, ids=[f"{k}-{n}" for n, (_, k) in enumerate(BAD_CASES)])
def test_bad_rig_file_names_file_and_key(tmp_path, rig, mutate, key):
    path = tmp_path / "lab_rig.toml"
    path.write_text(to_toml(mutate(rig.as_dict())))
    with pytest.raises(RigConfigError) as info:
        RigModel.load(path)
    message = str(info.value)
    assert str(path) in message
    assert f"'{key}'" in message
    assert info.value.key == key
    assert isinstance(info.value, ValueError)


def test_bad_rig_file_messages_say_what_is_accepted(tmp_path, rig):
    path = tmp_path / "r.toml"
    path.write_text(to_toml(edit("axes.light_azimuth.sped", 90.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match="accepted: min, max, speed, accel"):
        RigModel.load(path)
    path.write_text(to_toml(edit("axes.sensor_azimuth.speed", -90.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match="positive number"):
        RigModel.load(path)
    path.write_text(to_toml(edit("axes.light_elevation.min", 80.0)(rig.as_dict())))
    with pytest.raises(RigConfigError, match="must be below"):
        RigModel.load(path)


def test_unreadable_or_broken_rig_file(tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text("settle_time = = 0.1\n")
    with pytest.raises(RigConfigError, match="not valid TOML") as info:
        RigModel.load(broken)
    assert str(broken) in str(info.value)
    missing = tmp_path / "nowhere.toml"
    with pytest.raises(RigConfigError, match="cannot be read") as info:
        RigModel.load(missing)
    assert str(missing) in str(info.value)
    not_text = tmp_path / "latin1.toml"
    not_text.write_bytes('name = "r\xe9f"\n'.encode("latin-1"))
    with pytest.raises(RigConfigError, match="is not UTF-8 text") as info:
        RigModel.load(not_text)
    assert str(not_text) in str(info.value)


def test_the_example_in_the_default_file_round_trips_through_to_toml(tmp_path, rig):
    path = tmp_path / "copy.toml"
    path.write_text(to_toml(rig.as_dict()))
    assert RigModel.load(path) == rig


# -- kinematics ------------------------------------------------------------------------------------


def test_pose_of_directions_and_back():
    pose = Pose.from_degrees(-120, 35, 60, 70)
    wi, wo = pose.directions()
    assert pose_of_directions(wi, wo).as_tuple() == pytest.approx(pose.as_tuple(), abs=1e-12)
    wi2, wo2 = directions_of_poses(np.array(pose.as_tuple()))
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


def test_one_pose_paths_agree_with_the_vectorised_ones(rig, whole_grid):
    """check_pose, cell_of_pose and move_time of a Pose take a plain-float path (the simulator's per-request
    cost); it must give what the array form gives, at the degenerate points too."""
    valid_flat, poses, reachable = whole_grid
    rng = np.random.default_rng(11)
    planned = poses[reachable][rng.choice(int(reachable.sum()), 3000, replace=False)]
    wild = np.column_stack([rng.uniform(-3.4, 3.4, 3000), rng.uniform(-0.1, 1.5, 3000),
                            rng.uniform(-3.0, 3.0, 3000), rng.uniform(-0.1, 1.5, 3000)])
    special = np.radians([[0, 0, 0, 0], [30, 0, 120, 0], [10, 40, 10, 40], [0, 40, 180, 40],
                          [0, 80, 150, 80], [0, 30, 3, 30], [-180, 45, 150, 10]])
    every = np.vstack([planned, wild, special])
    one = [Pose(*map(float, row)) for row in every]
    assert [rig.check_pose(p) for p in one] == rig.check_poses(every).tolist()
    assert [rig.cell_of_pose(p) for p in one] == rig.cells_of_poses(every).tolist()
    assert [rig.move_time(a, b) for a, b in zip(one, one[1:])] == rig.move_times(every[:-1], every[1:]).tolist()
    assert rig.move_time(one[0], one[0]) == 0.0
    assert rig.check_pose(Pose(0.0, float("inf"), 0.0, 0.3)) == "RANGE"
    with pytest.raises(ValueError, match="finite"):
        rig.cell_of_pose(Pose(float("nan"), 0.3, 0.0, 0.3))
    with pytest.raises(ValueError, match="opposite"):  # wo = -wi: no half vector
        half_diff_of_pair((0.6, 0.0, 0.8), (-0.6, 0.0, -0.8))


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
    model = RigModel.from_dict(d)
    valid = np.flatnonzero(geometric_valid_mask())
    cells = np.concatenate([np.random.default_rng(2).choice(valid, 20000, replace=False), valid[:2000]])
    c = model._candidates(cells, np.zeros((cells.size, 4)))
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


def test_vectorised_planner_agrees_with_single_cells_and_chains(rig, whole_grid):
    valid_flat, _, reachable = whole_grid
    rng = np.random.default_rng(11)
    cells = valid_flat[reachable][rng.choice(reachable.sum(), 400, replace=False)]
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


def test_a_rig_with_another_azimuth_range_plans_inside_it(rig, whole_grid):
    other = rig.as_dict()
    other["axes"]["sensor_azimuth"].update(min=0.0, max=300.0)
    other["axes"]["light_azimuth"].update(min=-40.0, max=320.0)
    other = RigModel.from_dict(other)
    valid_flat, _, _ = whole_grid
    cells = valid_flat[np.random.default_rng(5).choice(valid_flat.size, 5000, replace=False)]
    poses, ok = other.poses_for_cells(cells)
    assert ok.sum() > 3000
    assert np.all(other.check_poses(poses[ok]) == None)  # noqa: E711
    assert np.array_equal(other.cells_of_poses(poses[ok]), cells[ok])
    assert (poses[ok][:, 2] > math.pi).any()  # used the part of the range beyond 180 degrees


# -- timing ------------------------------------------------------------------------------------------


def test_single_axis_move_time_matches_the_trapezoid(rig):
    home = Pose.from_degrees(0, 30, 0, 30)
    settle = 0.15
    # light azimuth: 90 deg/s, 180 deg/s^2, full speed after 45 degrees of accelerating + braking
    assert rig.move_time(home, Pose.from_degrees(20, 30, 0, 30)) == pytest.approx(2 * math.sqrt(20 / 180) + settle)
    assert rig.move_time(home, Pose.from_degrees(45, 30, 0, 30)) == pytest.approx(2 * math.sqrt(45 / 180) + settle)
    assert rig.move_time(home, Pose.from_degrees(-150, 30, 0, 30)) == pytest.approx(150 / 90 + 90 / 180 + settle)
    # elevation: 60 deg/s, 120 deg/s^2, full speed after 30 degrees
    assert rig.move_time(home, Pose.from_degrees(0, 40, 0, 30)) == pytest.approx(2 * math.sqrt(10 / 120) + settle)
    assert rig.move_time(home, Pose.from_degrees(0, 30, 0, 80)) == pytest.approx(50 / 60 + 60 / 120 + settle)
    # azimuths do not wrap: -170 -> 170 is 340 degrees, not 20
    a, b = Pose.from_degrees(0, 30, -140, 30), Pose.from_degrees(0, 30, 140, 30)
    assert rig.move_time(a, b) == pytest.approx(280 / 90 + 0.5 + settle)


def test_move_time_is_the_slowest_axis_and_zero_for_no_move(rig):
    a = Pose.from_degrees(0, 30, 0, 30)
    b = Pose.from_degrees(20, 80, 10, 35)
    assert rig.move_time(a, b) == pytest.approx(max(2 * math.sqrt(20 / 180), 50 / 60 + 0.5) + 0.15)
    assert rig.move_time(a, a) == 0.0
    assert rig.move_timeout(a, a) == 1.0
    assert rig.move_timeout(a, b) == pytest.approx(2 * rig.move_time(a, b) + 1.0)
    many = rig.move_times(np.array([a.as_tuple(), b.as_tuple()]), np.array(b.as_tuple()))
    assert many == pytest.approx([rig.move_time(a, b), 0.0])
