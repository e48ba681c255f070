"""The plan object: its file round trip, and an edited plan that still loads and estimates."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from gonio.acquisition.plan import Plan


def test_json_round_trip(reference_plan, tmp_path):
    plan = dataclasses.replace(reference_plan)  # save() records the path in the plan: keep the shared one as it was
    path = tmp_path / "plan.json"
    plan.save(path)
    assert plan.source == str(path)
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
