"""OphydRig: gonio's engine, store and resume on ophyd-async devices (issue 15, target (b)).

The rig is ophyd-async's own simulated motors with a detector fed by gonio's
simulator optics (:mod:`gonio.bluesky.sim_optics`), configured by a rig TOML
with an ``[ophyd]`` table, as ``gonio acquire --device ophyd:RIG.toml`` uses
it.  The checks:

- a plan completes through gonio's RunEngine with a pause and a resume in
  the middle, once per entry, every reading at a pose the rig reaches and
  equal (noise off) to the material's table at the pose the motors were at;
- ``kill -9`` of a real ``gonio acquire --device ophyd:...`` process, then
  ``gonio acquire --run ID``: what was stored before is untouched, the rest
  measured once each, nothing twice;
- the same plan on the same noise-free simulator stores the same readings
  through an OphydRig on :func:`gonio.bluesky.rig_devices.connect_rig`'s
  devices as through gonio's SerialRig;
- a device error on the ophyd side (a stalling rig behind
  :func:`gonio.bluesky.rig_devices.connect_rig`) fails the run with the same
  DeviceFault and events as the same fault under a SerialRig;
- bad ``[ophyd]`` tables are refused naming the key, and the HTTP API's
  device check never takes an ``ophyd:`` device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

pytest.importorskip("ophyd_async")
pytest.importorskip("bluesky")

from gonio.acquisition.engine import RunEngine
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.devices.base import DeviceError, Pose
from gonio.devices.kinematics import cell_of_pose
from gonio.devices.ophyd_config import load_ophyd_config, ophyd_device
from gonio.devices.ophyd_rig import OphydRig, device_factory
from gonio.devices.rig_file import RigConfigError
from gonio.devices.rig_model import RigModel
from gonio.devices.urls import DeviceUrlError, check_device_url
from gonio.reconstruction.materials import builtin_table
from gonio.self_command import gonio_command
from gonio.sim.launch import simulator

from run_support import TIMEOUT, kill_when_stored, wait_for

MATERIAL = "glossy-plastic"
ENTRIES = 400
STOP_AT = 80


def rig_text():
    return resources.files("gonio.devices").joinpath("default_rig.toml").read_text(encoding="utf-8")


def write_rig(path, ophyd):
    """The reference rig's file with ``ophyd`` (TOML text) appended."""
    path.write_text(rig_text() + "\n" + ophyd, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def table_path(glossy_plastic_file):
    """The simulator's material as a MERL table (conftest's, written once per session)."""
    assert MATERIAL == "glossy-plastic"
    return glossy_plastic_file


@pytest.fixture(scope="module")
def table(table_path):
    return builtin_table(MATERIAL).reshape(-1, 3)


@pytest.fixture(scope="module")
def sim_rig(tmp_path_factory, table_path):
    """A rig file whose devices are SimMotors and the optics detector (noise off, 0.2 ms of wall per ms)."""
    return write_rig(tmp_path_factory.mktemp("rig") / "sim_rig.toml",
                     '[ophyd]\nfactory = "gonio.bluesky.sim_optics:sim_optics_rig"\n'
                     f'[ophyd.args]\nmaterial = "{table_path}"\nexposure_sleep = 0.0002\n')


@pytest.fixture(scope="module")
def plan():
    plan = make_plan(None, count=ENTRIES + 60, seed=3, rig=RigModel.default(), exposure_ms=10.0).to_dict()
    plan["entries"] = plan["entries"][:ENTRIES]
    return plan


def check_readings(store, run_id, plan, rig, table):
    """One reading per entry, each at a reachable pose and equal to the table where the motors were."""
    readings = store.readings(run_id, limit=100_000)
    entries = [r["entry"] for r in readings]
    assert len(entries) == len(set(entries)) == len(plan["entries"]), "an entry was stored twice or not at all"
    assert set(entries) == {e["entry"] for e in plan["entries"]}
    poses = {e["entry"]: e["pose_deg"] for e in plan["entries"]}
    for r in readings:
        assert r["pose_deg"] == pytest.approx(poses[r["entry"]])
        pose = Pose.from_degrees(r["pose_deg"])
        assert rig.check_pose(pose) is None, f"a reading at an unreachable pose {r['pose_deg']}"
        if r["reflectance"] is not None:
            assert r["reflectance"] == pytest.approx(table[cell_of_pose(pose)], rel=1e-6, abs=1e-12)
    assert sum(r["reflectance"] is not None for r in readings) > 0.9 * len(readings)
    return readings


def test_a_plan_on_sim_motors_pauses_resumes_and_completes_through_gonios_engine(tmp_path, sim_rig, plan, table):
    rig = load_ophyd_config(sim_rig).rig
    device = ophyd_device(f"ophyd:{sim_rig}")
    with Store(tmp_path / "runs.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan), device)
        engine = RunEngine(store, device_factory=device_factory(), rig=rig)
        heard = []
        engine.add_listener(lambda e: heard.append(e["entry"]) if e["kind"] == "reading" else None)
        engine.start(run_id)
        wait_for(lambda: store.reading_count(run_id) >= STOP_AT)
        engine.pause(run_id, timeout=TIMEOUT)
        assert engine.state(run_id) == "paused"
        paused_at = store.reading_count(run_id)
        assert STOP_AT <= paused_at < ENTRIES
        engine.resume(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        assert len(heard) == len(set(heard)) == ENTRIES, "an entry was measured twice"
        check_readings(store, run_id, plan, rig, table)
        events = store.events(run_id)
        connected = [e["data"] for e in events if e["kind"] == "connected"]
        assert connected[0]["identity"]["model"] == "ophyd-async-sim-optics"
        whys = [e["data"]["why"] for e in events if e["kind"] == "calibration"]
        assert whys[:2] == ["start", "resume"], whys  # a fresh reference after the pause
        states = [e["data"]["state"] for e in events if e["kind"] == "state"]
        assert states == ["created", "running", "paused", "running", "completed"]


def test_kill_9_of_gonio_acquire_on_an_ophyd_rig_then_resume_stores_nothing_twice(tmp_path, sim_rig, plan, table):
    path = tmp_path / "crash.sqlite"
    plan_path = tmp_path / "plan.json"
    plan_path.write_text(json.dumps(plan), encoding="utf-8")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    device = f"ophyd:{sim_rig}"
    command = gonio_command("acquire", "--device", device, "--db", path, "--every", 100_000, "--method", "fast")
    Store(path).close()  # the schema exists before the child writes, so the watcher can open it read-only
    kill_when_stored(command + ["--plan", plan_path], path, 1, STOP_AT, env=env)
    with Store(path) as store:
        run = store.get_run(1)
        assert run["state"] == "running"  # nobody marked it: its process died
        assert run["device"] == ophyd_device(device)  # the absolute path: resumable from anywhere
        before = {r["id"]: (r["entry"], r["time"], tuple(r["counts"])) for r in store.readings(1, limit=100_000)}
    assert STOP_AT <= len(before) < ENTRIES

    result = subprocess.run(command + ["--run", "1", "--json"], env=env, capture_output=True, text=True,
                            timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["state"] == "completed" and record["readings"] == record["planned"] == ENTRIES, record
    with Store(path) as store:
        readings = check_readings(store, 1, plan, load_ophyd_config(sim_rig).rig, table)
        after = {r["id"]: (r["entry"], r["time"], tuple(r["counts"])) for r in readings}
        assert {i: after[i] for i in before} == before, "a reading stored before the kill changed"
        new = [after[i][0] for i in after if i not in before]
        assert sorted(new) == sorted({e["entry"] for e in plan["entries"]} - {v[0] for v in before.values()})
        states = [e["data"]["state"] for e in store.events(1) if e["kind"] == "state"]
        assert states == ["created", "running", "interrupted", "running", "completed"]


def _completed_run(tmp_path, name, device, factory, plan, rig):
    with Store(tmp_path / f"{name}.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan), device)
        engine = RunEngine(store, device_factory=factory, rig=rig)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        return store.reading_arrays(run_id)


def test_an_ophyd_rig_over_the_wire_stores_what_a_serial_rig_stores(tmp_path, table_path, plan):
    """The same plan on the same (noise-free) simulator: SerialRig and OphydRig on connect_rig's devices."""
    rig = RigModel.default()
    short = dict(plan, entries=plan["entries"][:60])
    with simulator(table_path, "--speed", "0", "--no-noise") as (_, url):
        serial = _completed_run(tmp_path, "serial", url, device_factory(rig), short, rig)
    with simulator(table_path, "--speed", "0", "--no-noise") as (_, url):
        ophyd = write_rig(tmp_path / "wire_rig.toml", '[ophyd]\nfactory = "gonio.bluesky.rig_devices:connect_rig"\n'
                                                      f'[ophyd.args]\nurl = "{url}"\n')
        wire = _completed_run(tmp_path, "ophyd", ophyd_device(f"ophyd:{ophyd}"), device_factory(), short, rig)
    for key in ("entries", "cells", "pose_deg", "counts", "dark", "full_well", "exposure_ms", "gain", "flags"):
        np.testing.assert_array_equal(wire[key], serial[key], err_msg=key)
    for key in ("reflectance", "sigma"):
        np.testing.assert_allclose(wire[key], serial[key], rtol=1e-12, err_msg=key)


def _failed_run(tmp_path, name, device, factory, plan, rig):
    with Store(tmp_path / f"{name}.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan), device)
        engine = RunEngine(store, device_factory=factory, rig=rig)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "failed"
        run = store.get_run(run_id)
        faults = [e["data"] for e in store.events(run_id) if e["kind"] == "fault"]
        return run, faults, store.reading_count(run_id)


def test_a_device_error_behind_ophyd_fails_the_run_as_the_same_serial_fault_does(tmp_path, table_path, plan):
    rig = RigModel.default()
    short = dict(plan, entries=plan["entries"][:20])
    stall = ("--speed", "0", "--no-noise", "--stall-axis", "LE", "--stall-after", "5")
    with simulator(table_path, *stall) as (_, url):
        serial_run, serial_faults, serial_count = _failed_run(tmp_path, "serial", url, device_factory(rig), short,
                                                              rig)
    with simulator(table_path, *stall) as (_, url):
        ophyd = write_rig(tmp_path / "wire_rig.toml", '[ophyd]\nfactory = "gonio.bluesky.rig_devices:connect_rig"\n'
                                                      f'[ophyd.args]\nurl = "{url}"\nhome = false\n')
        ophyd_run, ophyd_faults, ophyd_count = _failed_run(tmp_path, "ophyd", ophyd_device(f"ophyd:{ophyd}"),
                                                           device_factory(), short, rig)
    assert serial_run["reason"].startswith("DeviceFault: ") and "STALL" in serial_run["reason"]
    assert ophyd_run["reason"].split(":", 2)[0] == "DeviceFault" and "STALL" in ophyd_run["reason"]
    assert ophyd_faults[0]["error"] == serial_faults[0]["error"] == "DeviceFault"
    assert ophyd_faults[0]["transcript"], "the driver's transcript travels with the error"
    assert ophyd_count == serial_count


def test_ophyd_rig_refuses_an_unreachable_pose_before_any_motor_turns(sim_rig):
    with OphydRig.from_file(sim_rig) as rig:
        rig.home()
        start = rig.position()
        with pytest.raises(Exception, match="RJ BLOCKED") as info:
            rig.move_to(Pose.from_degrees(0, 30, 0, 30))  # the sensor on the light
        assert info.value.reason == "BLOCKED"
        with pytest.raises(Exception, match="RJ RANGE"):
            rig.move_to(Pose.from_degrees(0, 30, 170, 30))
        assert rig.position() == start
        reading = rig.reference(10.0)
        assert reading.counts == pytest.approx((100 + 50_000,) * 3) and not reading.saturated


@pytest.mark.parametrize("ophyd, key, message", [
    ("", "ophyd", "missing"),
    ('[ophyd]\nfactory = "no colon"\n', "ophyd.factory", "package.module:function"),
    ('[ophyd]\nfactory = "a.b:c"\nspeed = 3\n', "ophyd.speed", "unknown key"),
    ('[ophyd]\nfactory = "a.b:c"\n[ophyd.axes]\nlight_azimuth = "x"\n', "ophyd.axes", "exactly the keys"),
    ('[ophyd]\nfactory = "a.b:c"\ntimeout = -1\n', "ophyd.timeout", "number of seconds"),
    ('[ophyd]\nfactory = "a.b:c"\nlamp = 3\n', "ophyd.lamp", "or false"),
])
def test_a_bad_ophyd_table_is_refused_naming_the_key(tmp_path, ophyd, key, message):
    path = write_rig(tmp_path / "rig.toml", ophyd)
    with pytest.raises(RigConfigError, match=message) as info:
        load_ophyd_config(path)
    assert info.value.key == key and str(path) in str(info.value)


def test_a_factory_that_cannot_be_imported_fails_connect_naming_it(tmp_path):
    path = write_rig(tmp_path / "rig.toml", '[ophyd]\nfactory = "gonio.no_such_module:rig"\n')
    rig = OphydRig.from_file(path)  # checked, not imported: the import is the run's, at connect
    with pytest.raises(DeviceError, match="connecting failed: RigConfigError: .*cannot import 'gonio.no_such_module'"):
        rig.connect()  # a DeviceError: a run fails with the reason, as on a port that does not open


def test_the_rig_file_with_an_ophyd_table_is_still_a_rig_for_planning(sim_rig):
    assert RigModel.load(sim_rig).as_dict() == RigModel.default().as_dict()


def test_the_api_device_check_never_takes_an_ophyd_device(sim_rig):
    for device in (f"ophyd:{sim_rig}", "ophyd:rig.toml", f"ophyd://{sim_rig}"):
        with pytest.raises(DeviceUrlError):
            check_device_url(device)


def test_relative_ophyd_devices_are_recorded_absolute(tmp_path, sim_rig, monkeypatch):
    monkeypatch.chdir(sim_rig.parent)
    assert ophyd_device(f"ophyd:{sim_rig.name}") == f"ophyd:{sim_rig.resolve()}"
    with pytest.raises(RigConfigError, match="no rig file"):
        ophyd_device("ophyd:")
    assert np.isfinite(load_ophyd_config(sim_rig).timeout)
