"""Migrating a version 2 store made by the version 2 code itself, then measuring into it with today's run loop.

``data/store_v2_start.sql`` was written by ``data/make_store_v2_start.py``
run at the last commit whose store wrote schema version 2 (four runs in
four states, readings with and without reflectance, calibrations, run and
service events, a device of each kind), and dumped as SQL text.  Today's
gonio opens it, migrates it to version 3 and keeps every row; the old
readings' sigma is unknown (NULL, None, NaN), and a run measured into the
migrated file by the real engine on the real simulator stores a sigma with
every calibrated reading: the one :func:`reflectance_sigma` gives from the
stored counts, calibration and the engine rig's sensor.
"""

from __future__ import annotations

import dataclasses
import math
import sqlite3

import numpy as np
import pytest

from gonio.acquisition.engine import RunEngine
from gonio.acquisition.store import SCHEMA_VERSION, Store
from gonio.devices.base import Flag, Pose, Reading
from gonio.devices.calibration import Calibration
from gonio.devices.kinematics import cos_theta_i
from gonio.devices.rig_model import RigModel
from gonio.devices.sensor import SensorModel, reflectance_sigma
from gonio.sim.launch import simulator

from run_support import TIMEOUT
from store_support import v2_start_file

TABLES = ("meta", "plans", "runs", "readings", "events", "calibrations", "devices")


def rows_of(path):
    conn = sqlite3.connect(path)
    found = {table: conn.execute(f"SELECT * FROM {table} ORDER BY rowid").fetchall() for table in TABLES}
    conn.close()
    return found


@pytest.fixture()
def migrated(tmp_path):
    """``(path, rows before)``: the version 2 file, opened once by a writer (so migrated)."""
    path = v2_start_file(tmp_path / "v2.db")
    before = rows_of(path)
    assert before["meta"] == [("schema_version", "2")]
    Store(path).close()
    return path, before


def test_every_row_of_a_version_2_store_survives_the_migration(migrated):
    path, before = migrated
    after = rows_of(path)
    assert SCHEMA_VERSION == 3 and after["meta"] == [("schema_version", "3")]
    for table in TABLES[1:]:
        if table != "readings":
            assert after[table] == before[table], table
    assert len(before["readings"]) == 15
    assert [row[:-3] for row in after["readings"]] == before["readings"]  # every value, exactly
    assert all(row[-3:] == (None, None, None) for row in after["readings"])


def test_a_migrated_store_reads_back_with_sigma_unknown(migrated):
    path, _ = migrated
    with Store(path, read_only=True) as store:
        assert store.schema_version() == 3
        runs = store.list_runs()
        assert [(r["state"], r["readings"], r["planned"]) for r in runs] == [
            ("completed", 8, 8), ("interrupted", 5, 8), ("paused", 2, 4), ("created", 0, 4)]
        readings = store.readings(1)
        assert [r["sigma"] for r in readings] == [None] * 8
        assert readings[3]["reflectance"] is None and readings[3]["flags"] == int(Flag.SATURATED)
        assert all(r["reflectance"] is not None for i, r in enumerate(readings) if i != 3)
        arrays = store.reading_arrays(2)
        assert arrays["sigma"].shape == (5, 3) and np.isnan(arrays["sigma"]).all()
        assert np.isfinite(arrays["reflectance"][[0, 1, 2, 4]]).all()
        assert [d["kind"] for d in store.list_devices()] == ["port", "simulator"]
        assert store.latest_calibration(2)["exposure_ms"] == 20.0
        assert [e["data"] for e in store.events() if e["run_id"] is None] == [{"started": True}]


@pytest.mark.parametrize("where", ["engine rig", "plan rig"])
def test_a_run_measured_into_a_migrated_store_stores_its_sigma(migrated, where):
    """The sigma is the one of the plan's rig's sensor when the plan embeds one, else the engine rig's."""
    path, before = migrated
    sensor = SensorModel(read_noise=40.0, electrons_per_count=0.5)  # not the simulator's: sigma follows the rig
    with simulator("glossy-plastic", "--speed", "0", "--seed", "3") as (_, url), Store(path) as store:
        if where == "engine rig":  # plan 1 was made by version 2: its rig has no sensor table
            plan_id, rig = 1, dataclasses.replace(RigModel.default(), sensor=sensor)
        else:
            plan = store.get_plan(1)
            plan_id, rig = store.add_plan({**plan, "rig": {**plan["rig"], "sensor": sensor.as_dict()}}), None
        run_id = store.create_run(plan_id, url, reference="glossy-plastic", options={"exposure_ms": 10.0})
        engine = RunEngine(store, rig=rig)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        engine.shutdown()
        readings = store.readings(run_id)
        calibration = store.latest_calibration(run_id)
        assert store.readings(1) and all(r["sigma"] is None for r in store.readings(1))  # the old run's kept
    assert rows_of(path)["readings"][:15] == [row + (None, None, None) for row in before["readings"]]
    assert len(readings) == 8
    ref = Calibration(Reading(tuple(calibration["ref"]), calibration["dark"], 1e6, calibration["exposure_ms"],
                              calibration["gain"], Flag(0)))
    calibrated = [r for r in readings if r["reflectance"] is not None]
    assert calibrated
    for r in readings:
        if r["reflectance"] is None:
            assert r["sigma"] is None
            continue
        reading = Reading(tuple(r["counts"]), r["dark"], r["full_well"], r["exposure_ms"], r["gain"], Flag(r["flags"]))
        cos = cos_theta_i(Pose.from_degrees(r["pose_deg"]))
        assert r["sigma"] == pytest.approx(reflectance_sigma(reading, ref, cos, sensor).tolist(), rel=1e-12)
        assert all(math.isfinite(s) and s > 0 for s in r["sigma"])
        assert np.all(np.asarray(r["sigma"]) > reflectance_sigma(reading, ref, cos, SensorModel.default()))
