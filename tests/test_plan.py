"""Measurement plans: exact counts, valid poses, the ordering, the plan file and ``gonio plan``."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from gonio import cli
from gonio.acquisition import plan as plan_module
from gonio.acquisition.plan import (DEFAULT_EXPOSURE_MS, READOUT_MS, Plan, PlanError, format_duration,
                                    full_grid_seconds, make_plan)
from gonio.devices.base import Pose
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.sampling import sample_cells

RATE = 0.01


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


@pytest.fixture(scope="module")
def valid():
    return geometric_valid_mask()


@pytest.fixture(scope="module")
def plan():
    return make_plan(RATE, seed=3)


@pytest.fixture(scope="module")
def small_plan():
    """A small plan (878 entries) whose file the malformed-plan tests mutate."""
    return make_plan(0.001, seed=1)


def chained_moves(rig, cells):
    """Move seconds of measuring ``cells`` in the given order, poses chained from the home pose."""
    home = np.radians(rig.home_pose_deg)
    poses, reachable = rig.poses_for_cells(cells, previous=home, chain=True)
    assert reachable.all()
    path = np.vstack([home, poses])
    return float(rig.move_times(path[:-1], path[1:]).sum())


# --------------------------------------------------------------------------- the plan


def test_counts_are_exact(plan, valid, rig):
    c = plan.counts
    assert c["valid"] == int(valid.sum())
    assert c["sampled"] == int(round(RATE * valid.sum()))
    assert c["planned"] + c["unreachable"] == c["sampled"]
    assert c["planned"] == len(plan) and c["unreachable"] > 0
    # The planned cells are the drawn ones the rig can reach, each once; the dropped ones it cannot reach.
    drawn = sample_cells(valid, RATE, seed=3, block=(10, 10, 10))
    causes = rig.unreachable_causes(drawn)  # None: reachable (the rule of RigModel.reachable_mask)
    reachable = np.array([cause is None for cause in causes])
    assert np.array_equal(np.sort(plan.cells), drawn[reachable])
    assert c["unreachable"] == int((~reachable).sum())
    assert plan.entry_ids.tolist() == list(range(len(plan)))


def test_every_pose_is_accepted_and_measures_its_cell(plan, rig):
    poses = plan.poses()
    assert all(reason is None for reason in rig.check_poses(poses))
    assert np.array_equal(rig.cells_of_poses(poses), plan.cells)
    for i in (0, 1, len(plan) // 2, len(plan) - 1):  # the scalar forms too, through a Pose as a run sends it
        pose = Pose.from_degrees(plan.poses_deg[i])
        assert rig.check_pose(pose) is None
        assert rig.cell_of_pose(pose) == plan.cells[i]


def test_ordering_beats_random_and_grid_order(plan, rig):
    t = plan.travel_saved
    assert t["seconds"] > 0 and t["fraction"] > 0.3
    assert t["seconds"] == pytest.approx(t["random_order_seconds"] - t["planned_seconds"])
    assert t["planned_seconds"] == pytest.approx(plan.estimate()["move_seconds"])
    # The random-order figure is an estimate from a random stretch: check it against a whole random order.
    rng = np.random.default_rng(0)
    exact_random = chained_moves(rig, rng.permutation(plan.cells))
    assert t["random_order_seconds"] == pytest.approx(exact_random, rel=0.05)
    # And the tour beats measuring the same cells in grid order.
    assert t["planned_seconds"] < 0.9 * chained_moves(rig, np.sort(plan.cells))


def test_time_estimate(plan, rig):
    per_reading = (DEFAULT_EXPOSURE_MS + READOUT_MS) / 1000
    assert plan.estimated_seconds == pytest.approx(plan.travel_saved["planned_seconds"] + len(plan) * per_reading)
    poses = np.vstack([np.radians(rig.home_pose_deg), plan.poses()])
    moves = sum(rig.move_time(Pose(*a), Pose(*b)) for a, b in zip(poses[:-1], poses[1:]))
    assert plan.travel_saved["planned_seconds"] == pytest.approx(moves)
    # Every reachable valid cell: about the planned fraction of the sampled ones.
    reachable = plan.counts["valid"] * plan.counts["planned"] / plan.counts["sampled"]
    assert plan.full_grid_seconds > 0.97 * reachable * (rig.settle_time + per_reading)
    assert plan.full_grid_seconds == pytest.approx(full_grid_seconds(rig))
    assert plan.full_grid_seconds > 50 * plan.estimated_seconds  # 1 % of the cells


def test_make_plan_refuses_bad_arguments():
    for kwargs in ({"rate": 0}, {"rate": 1.5}, {"rate": float("nan")}, {"rate": 0.01, "seed": -1},
                   {"rate": 0.01, "block": (10, 10)}, {"rate": 0.01, "exposure_ms": 0}):
        with pytest.raises(ValueError):
            make_plan(**kwargs)


def test_format_duration():
    assert format_duration(42) == "42 s"
    assert format_duration(12 * 60) == "12 min"
    assert format_duration(7 * 3600 + 12 * 60) == "7 h 12 min"
    assert format_duration(86 * 3600) == "3 d 14 h"


# --------------------------------------------------------------------------- the file


def test_json_round_trip(plan, tmp_path):
    path = tmp_path / "plan.json"
    plan.save(path)
    text = path.read_text()
    assert json.loads(text)["format"] == "gonio-plan"
    assert text.count("\n") < len(plan) + 80  # one entry per line
    loaded = Plan.load(path)
    assert loaded.to_dict() == plan.to_dict()
    assert np.array_equal(loaded.poses_deg, plan.poses_deg) and np.array_equal(loaded.cells, plan.cells)
    assert loaded.estimate()["total_seconds"] == pytest.approx(plan.estimated_seconds)
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temporary file


def test_edited_plan_loads(small_plan, tmp_path):
    data = small_plan.to_dict()
    entries = data["entries"]
    # Remove some entries, move the last to the front, re-measure a cell under a new number.
    edited = [entries[-1]] + entries[10:400] + [dict(entries[20], entry=10_000)]
    data["entries"] = edited
    data["note"] = "edited by hand"
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(data, indent=1))
    loaded = Plan.load(path)
    assert len(loaded) == len(edited)
    assert loaded.entry_ids[0] == entries[-1]["entry"] and loaded.entry_ids[-1] == 10_000
    assert loaded.entry_cells()[10_000] == entries[20]["cell"]
    assert loaded.counts == small_plan.counts  # as made; estimate() describes the entries as they are
    assert loaded.estimate()["entries"] == len(edited)
    skipped = loaded.estimate(skip={int(loaded.entry_ids[0])})
    assert skipped["entries"] == len(edited) - 1


def _mutations(plan_dict):
    """``(description, field named in the error, mutate(data))`` of malformed plans."""
    def set_(key, value):
        def mutate(d):
            d[key] = value
        return mutate

    def entry(i, key, value):
        def mutate(d):
            d["entries"][i][key] = value
        return mutate

    def drop(key):
        def mutate(d):
            del d[key]
        return mutate

    other_cell = plan_dict["entries"][7]["pose_deg"]
    return [
        ("format", "format", set_("format", "gonio-run")),
        ("newer version", "version", set_("version", 2)),
        ("version as text", "version", set_("version", "1")),
        ("version as bool", "version", set_("version", True)),
        ("rate out of range", "rate", set_("rate", 1.5)),
        ("rate as text", "rate", set_("rate", "0.05")),
        ("seed float", "seed", set_("seed", 1.5)),
        ("block short", "block", set_("block", [10, 10])),
        ("block zero", "block[1]", set_("block", [10, 0, 10])),
        ("rig speed", "rig.axes.light_azimuth.speed",
         lambda d: d["rig"]["axes"]["light_azimuth"].__setitem__("speed", -1)),
        ("rig not a table", "rig", set_("rig", "default")),
        ("exposure", "exposure_ms", set_("exposure_ms", 0)),
        ("home pose", "home_pose_deg", set_("home_pose_deg", [0, 0, 30])),
        ("counts missing key", "counts.planned", lambda d: d["counts"].pop("planned")),
        ("counts do not add up", "counts", lambda d: d["counts"].__setitem__("unreachable", 1)),
        ("estimated seconds", "estimated_seconds", set_("estimated_seconds", -1)),
        ("travel saved", "travel_saved.fraction", lambda d: d["travel_saved"].__setitem__("fraction", None)),
        ("unknown field", "colour", set_("colour", "red")),
        ("missing field", "created", drop("created")),
        ("entries not a list", "entries", set_("entries", {"0": 1})),
        ("entry not an object", "entries[4]", lambda d: d["entries"].__setitem__(4, [1, 2, 3])),
        ("entry missing key", "entries[4].cell", lambda d: d["entries"][4].pop("cell")),
        ("entry extra key", "entries[4].colour", entry(4, "colour", 1)),
        ("entry number negative", "entries[3].entry", entry(3, "entry", -1)),
        ("entry number float", "entries[3].entry", entry(3, "entry", 3.0)),
        ("duplicate entry", "entries[5].entry", entry(5, "entry", 2)),
        ("cell out of range", "entries[12].cell", entry(12, "cell", 1_458_000)),
        ("cell negative", "entries[12].cell", entry(12, "cell", -5)),
        ("cell as text", "entries[12].cell", entry(12, "cell", "12")),
        ("pose count", "entries[12].pose_deg", entry(12, "pose_deg", [0, 10, 20])),
        ("pose not numbers", "entries[12].pose_deg[1]", entry(12, "pose_deg", [0, "ten", 20, 30])),
        ("pose out of range", "entries[12].pose_deg", entry(12, "pose_deg", [0, 85, 20, 30])),
        ("pose of another cell", "entries[12].pose_deg", entry(12, "pose_deg", other_cell)),
    ]


def test_malformed_plans_name_the_field(small_plan, tmp_path):
    base = small_plan.to_dict()
    for description, field, mutate in _mutations(base):
        data = copy.deepcopy(base)
        mutate(data)
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(data))
        with pytest.raises(PlanError) as info:
            Plan.load(path)
        message = str(info.value)
        assert info.value.field == field, (description, message)
        assert str(path) in message and f"'{field}'" in message, (description, message)
        assert len(message) < 400, message


def test_broken_files(small_plan, tmp_path):
    text = small_plan.to_json()
    cases = {
        "truncated.json": text[: len(text) // 2],
        "empty.json": "",
        "nan.json": text.replace('"estimated_seconds": ', '"estimated_seconds": NaN, "x": ', 1),
        "list.json": "[1, 2, 3]",
    }
    for name, content in cases.items():
        path = tmp_path / name
        path.write_text(content)
        with pytest.raises(PlanError) as info:
            Plan.load(path)
        assert str(path) in str(info.value), str(info.value)
    with pytest.raises(PlanError, match="not valid JSON"):
        Plan.load(tmp_path / "truncated.json")
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(PlanError, match="UTF-8"):
        Plan.load(tmp_path / "binary.json")
    with pytest.raises(PlanError, match="cannot be read"):
        Plan.load(tmp_path / "missing.json")


def test_plan_on_another_rig_with_a_limit_on_a_grid_angle(monkeypatch):
    """A rig whose shadow limit lies exactly on a grid angle (theta_d = 3 deg) and a narrower sensor azimuth."""
    monkeypatch.setattr(plan_module, "full_grid_seconds", lambda *args, **kwargs: 1e6)  # not under test here
    data = RigModel.default().as_dict()
    data["min_arm_angle"] = 6.0
    data["axes"]["sensor_azimuth"].update(min=-120.0, max=100.0)
    other = RigModel.from_dict(data)
    plan = make_plan(0.001, rig=other)
    assert plan.counts["planned"] + plan.counts["unreachable"] == plan.counts["sampled"]
    poses = plan.poses()
    assert all(reason is None for reason in other.check_poses(poses))
    assert np.array_equal(other.cells_of_poses(poses), plan.cells)
    assert Plan.from_json(plan.to_json()).rig_model() == other


# --------------------------------------------------------------------------- gonio plan


def test_cli_plan(tmp_path, capsys):
    out = tmp_path / "plan.json"
    assert cli.main(["plan", "--rate", "1%", "--seed", "3", "--exposure", "10", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    for words in ("cells planned", "cells unreachable", "estimated duration", "full-grid run", "travel saved",
                  f"wrote {out}"):
        assert words in printed, printed
    loaded = Plan.load(out)
    assert f"{loaded.counts['planned']:,}" in printed and f"{loaded.counts['unreachable']:,}" in printed
    assert format_duration(loaded.estimated_seconds) in printed
    assert format_duration(loaded.full_grid_seconds) in printed

    out2 = tmp_path / "plan2.json"
    assert cli.main(["plan", "--rate", "0.01", "--seed", "3", "--block", "10x10x20", "-o", str(out2), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["block"] == [10, 10, 20] and summary["output"] == str(out2)
    assert summary["entries"] == summary["counts"]["planned"] == len(Plan.load(out2))


def _run_gonio(*args):
    return subprocess.run([sys.executable, "-m", "gonio", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("args,words", [
    (["--rate", "0"], ["--rate", "(0, 1]"]),
    (["--rate", "abc"], ["--rate", "not a number"]),
    (["--rate", "0.05", "--block", "10x10"], ["--block"]),
    (["--rate", "0.05", "--exposure", "-1"], ["--exposure"]),
])
def test_cli_plan_bad_arguments(tmp_path, args, words):
    result = _run_gonio("plan", *args, "-o", tmp_path / "p.json")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gonio: error: "), result.stderr
    for word in words:
        assert word in lines[0]
    assert not (tmp_path / "p.json").exists()


def test_cli_plan_bad_rig_and_output(tmp_path, capsys):
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text("settle_time = -1\n")
    assert cli.main(["plan", "--rate", "0.01", "--rig", str(rig_file), "-o", str(tmp_path / "p.json")]) == 2
    assert "rig.toml" in capsys.readouterr().err
    assert cli.main(["plan", "--rate", "0.01", "-o", str(tmp_path / "nowhere" / "p.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
