"""The plan file's checks: a malformed plan names the file and the field, a broken file says why."""

from __future__ import annotations

import copy
import json

import pytest

from gonio.acquisition.plan import Plan
from gonio.acquisition.plan_file import PlanError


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
