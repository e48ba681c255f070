"""Exposure control through the run engine against the real simulator process, the plan file, the CLI and the API.

One simulator (``--speed 0``, default noise) serves a dark material (the
built-in glossy plastic scaled to a tenth, written as a MERL table), so
that most readings at the fixed 10 ms are dim; plans are a 0.5 % plan cut
to a few hundred entries, in tour order.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from gonio.acquisition.engine import RunEngine
from gonio.acquisition.plan import Plan
from gonio.acquisition.plan_file import PlanError
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import write_merl
from gonio.sim.launch import start_simulator, stop_simulator

from cli_support import run_gonio
from run_support import TIMEOUT

N = 300


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    path = tmp_path_factory.mktemp("material") / "dim-plastic.binary"
    write_merl(path, builtin_table("glossy-plastic") * 0.1)
    proc, url = start_simulator(str(path), "--speed", "0")
    try:
        yield url
    finally:
        stop_simulator(proc)


@pytest.fixture(scope="module")
def plans():
    """``(auto, fixed)``: the same 0.5 % plan with the automatic exposure and at a fixed 10 ms, cut to N entries."""
    rig = RigModel.default()
    auto = make_plan(0.005, seed=2, rig=rig)
    fixed = make_plan(0.005, seed=2, rig=rig, exposure_ms=10.0)
    cut = []
    for plan in (auto, fixed):
        data = plan.to_dict()
        data["entries"] = data["entries"][:N]
        cut.append(data)
    return cut


def measure(tmp_path, name, plan, url, options=None):
    """Run ``plan`` to completion on ``url``: ``(readings arrays, the run's events)``."""
    with Store(tmp_path / f"{name}.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan), url, options=options)
        engine = RunEngine(store)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        progress = engine.progress(run_id)
        return store.reading_arrays(run_id), store.events(run_id), progress


def exposure_event(events):
    found = [e for e in events if e["kind"] == "exposure"]
    assert len(found) == 1
    return found[0]["data"]


def test_auto_raises_dim_readings_within_max_exposure_and_budget(tmp_path, sim, plans):
    auto_plan, fixed_plan = plans
    fixed, fixed_events, _ = measure(tmp_path, "fixed", fixed_plan, sim)
    auto, auto_events, progress = measure(tmp_path, "auto", auto_plan, sim, options={"max_exposure_ms": 150.0})
    assert np.all(fixed["exposure_ms"] == 10.0)
    signal = {name: (a["counts"] - a["dark"][:, None]).max(axis=1) for name, a in (("fixed", fixed), ("auto", auto))}
    dim = signal["fixed"] < 20_000
    assert dim.mean() > 0.5  # the material is dark at 10 ms
    assert np.median(signal["auto"][dim]) > 3 * np.median(signal["fixed"][dim])
    assert auto["exposure_ms"].max() <= 150.0
    assert not np.isnan(auto["reflectance"]).any()
    # the same reflectance either way (within the noise of the dim fixed readings)
    ratio = np.median(auto["reflectance"][dim] / fixed["reflectance"][dim])
    assert ratio == pytest.approx(1.0, abs=0.05)
    record = exposure_event(auto_events)
    assert record["policy"]["exposure"] == "auto" and record["pre"] >= 1
    assert record["exposures"] >= N
    # the budget is a bound: exposure + readout of every exposure taken, against the plan's
    budget_ms = auto_plan["exposure_budget_ms"]
    assert record["exposure_seconds"] <= N * budget_ms / 1000.0 + 1e-9
    stored = float(np.sum(auto["exposure_ms"] + auto_plan["readout_ms"])) / 1000.0
    assert stored <= record["exposure_seconds"] + 1e-9  # re-measures and pre-exposures cost too
    assert record["rig_seconds"] == pytest.approx(auto_plan["travel_saved"]["planned_seconds"]
                                                  + record["exposure_seconds"])
    assert progress["exposures"]["exposures"] == record["exposures"]
    assert exposure_event(fixed_events)["policy"] == {"exposure": 10.0}


def test_fixed_exposure_option_overrides_an_auto_plan(tmp_path, sim, plans):
    auto_plan, _ = plans
    plan = dict(auto_plan, entries=auto_plan["entries"][:40])
    readings, events, _ = measure(tmp_path, "override", plan, sim, options={"exposure_ms": 20.0})
    assert np.all(readings["exposure_ms"] == 20.0)
    assert exposure_event(events)["pre"] == 0


def test_plan_files_old_and_auto(tmp_path, plans):
    auto_plan, fixed_plan = plans
    assert "exposure" not in fixed_plan  # a fixed plan's file is as before
    old = Plan.from_dict(fixed_plan)
    assert not old.auto_exposure and old.reading_seconds() == pytest.approx(0.06)
    again = Plan.from_json(Plan.from_dict(auto_plan).to_json())
    assert again.auto_exposure and again.exposure_budget_ms == auto_plan["exposure_budget_ms"]
    assert again.estimate()["reading_seconds"] == pytest.approx(N * again.exposure_budget_ms / 1000.0)
    for change, field in (({"exposure": "sometimes"}, "exposure"), ({"exposure": 10.0}, "exposure"),
                          ({"exposure_budget_ms": 1e9}, "exposure_budget_ms"),
                          ({"exposure_target": 2}, "exposure_target"),
                          ({"max_exposure_ms": -1}, "max_exposure_ms")):
        with pytest.raises(PlanError, match=field) as caught:
            Plan.from_dict({**auto_plan, **change})
        assert caught.value.field == field
    with pytest.raises(PlanError, match="only with"):
        Plan.from_dict({**fixed_plan, "max_exposure_ms": 100.0})


def test_plan_estimate_with_auto_is_at_most_115_percent(tmp_path):
    auto_out, fixed_out = tmp_path / "auto.json", tmp_path / "fixed.json"
    result = run_gonio("plan", "--rate", "0.3%", "-o", str(auto_out), "--json")
    assert result.returncode == 0, result.stderr
    assert run_gonio("plan", "--rate", "0.3%", "--exposure", "10", "-o", str(fixed_out)).returncode == 0
    auto, fixed = Plan.load(auto_out), Plan.load(fixed_out)
    assert json.loads(result.stdout)["exposure"] == "auto"
    assert auto.estimated_seconds <= 1.15 * fixed.estimated_seconds
    assert auto.estimated_seconds > 1.1 * fixed.estimated_seconds
    printed = run_gonio("plan", "--rate", "0.3%", "-o", str(auto_out)).stdout
    assert "at most" in printed and "budget" in printed


@pytest.mark.parametrize("args, words", [
    (["--exposure", "sometimes"], "--exposure"),
    (["--exposure", "0"], "--exposure"),
    (["--exposure-target", "1.5"], "--exposure-target"),
    (["--max-exposure-ms", "1e6"], "--max-exposure-ms"),
    (["--exposure", "10", "--exposure-target", "0.3"], "go with --exposure auto"),
])
def test_cli_refuses_bad_exposures_in_one_line(tmp_path, args, words):
    result = run_gonio("plan", "--rate", "0.3%", "-o", str(tmp_path / "p.json"), *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gonio: error:") and words in lines[0]
    assert not (tmp_path / "p.json").exists()


BAD_PLANS = [
    ({"rate": 0.003, "exposure": "sometimes"}, "exposure"),
    ({"rate": 0.003, "exposure": -5}, "exposure"),
    ({"rate": 0.003, "exposure": "auto", "exposure_target": 3}, "exposure_target"),
    ({"rate": 0.003, "exposure": 10, "max_exposure_ms": 100}, "go with exposure 'auto'"),
    ({"rate": 0.003, "exposure": 10, "exposure_ms": 10}, "not both"),
]


def test_api_plans_and_runs_take_the_exposure_policy_and_refuse_bad_ones_with_422(tmp_path):
    from api_support import client, thread_server

    with thread_server(tmp_path / "api.sqlite") as (base, _), client(base) as http:
        for body, words in BAD_PLANS:
            reply = http.post("/plans", json=body)
            assert reply.status_code == 422, (body, reply.text)
            assert words in json.dumps(reply.json()["detail"])
        reply = http.post("/plans", json={"rate": 0.003, "exposure": "auto", "exposure_target": 0.3})
        assert reply.status_code == 201, reply.text
        stored = http.get(f"/plans/{reply.json()['id']}/file").json()
        assert stored["exposure"] == "auto" and stored["exposure_target"] == 0.3
        fixed = http.post("/plans", json={"rate": 0.003, "exposure_ms": 10}).json()
        assert "exposure" not in http.get(f"/plans/{fixed['id']}/file").json()
        assert fixed["estimated_seconds"] < reply.json()["estimated_seconds"] <= 1.15 * fixed["estimated_seconds"]
        device = http.post("/devices", json={"url": "socket://127.0.0.1:1"})
        assert device.status_code == 201, device.text
        run = {"plan_id": fixed["id"], "device_id": device.json()["id"]}
        reply = http.post("/runs", json={**run, "exposure": 20, "exposure_target": 0.3})
        assert reply.status_code == 422 and "fixed exposure" in reply.text
        reply = http.post("/runs", json={**run, "exposure": "auto", "max_exposure_ms": 200})
        assert reply.status_code == 201, reply.text
