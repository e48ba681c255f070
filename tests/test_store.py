"""The sample store's queries and writes: durability, refusals, run states, paging, events and devices."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.acquisition.states import RunState
from gonio.acquisition.store import DeviceKind, DuplicateReading, InvalidInput, NotFound, StateError, Store
from gonio.devices.protocol import Flag

import store_support
from store_support import N_ENTRIES, reading_args, reading_tuple, running_run

plan, store = store_support.plan, store_support.store  # the fixtures


# --------------------------------------------------------------------------- durability


def test_readings_survive_reopening(tmp_path, plan):
    path = tmp_path / "s.db"
    with Store(path) as s:
        run_id = running_run(s, plan)
        ids = [s.add_reading(run_id, **reading_args(plan, i)) for i in range(3)]
    with Store(path) as s:
        assert [r["id"] for r in s.readings(run_id)] == ids
        assert s.measured_entries(run_id) == {int(e) for e in plan.entry_ids[:3]}
        assert s.get_run(run_id)["readings"] == 3 and s.get_run(run_id)["state"] == "running"
        assert s.get_plan(s.get_run(run_id)["plan_id"]) == plan.to_dict()

# --------------------------------------------------------------------------- refusals


def test_duplicate_reading_keeps_the_first(store, plan):
    run_id = running_run(store, plan)
    first = store.add_reading(run_id, **reading_args(plan, 4))
    with pytest.raises(DuplicateReading) as info:
        store.add_reading(run_id, **reading_args(plan, 4, counts=(9.0, 9.0, 9.0)))
    assert info.value.existing_id == first and info.value.entry == int(plan.entry_ids[4])
    assert store.reading_count(run_id) == 1
    assert store.readings(run_id)[0]["counts"] == [1004.0, 2004.0, 3004.0]


def test_a_batch_of_readings_is_stored_in_one_go_and_skips_stored_entries(store, plan):
    run_id = running_run(store, plan)
    first = store.add_reading(run_id, **reading_args(plan, 2))
    ids = store.add_readings(run_id, [reading_tuple(plan, i) for i in range(5)])
    assert ids[2] is None and all(isinstance(ids[i], int) for i in (0, 1, 3, 4))
    rows = {r["entry"]: r for r in store.readings(run_id)}
    assert len(rows) == 5 and rows[int(plan.entry_ids[2])]["id"] == first
    assert rows[int(plan.entry_ids[4])]["counts"] == [1004.0, 2004.0, 3004.0]
    assert store.add_readings(run_id, []) == []


def test_a_batch_with_one_bad_reading_stores_none_of_it(store, plan):
    run_id = running_run(store, plan)
    batch = [reading_tuple(plan, 0), reading_tuple(plan, 1, dark=float("nan")), reading_tuple(plan, 2)]
    with pytest.raises(InvalidInput, match="dark"):
        store.add_readings(run_id, batch)
    wrong_cell = [reading_tuple(plan, 0), reading_tuple(plan, 1, cell=int(plan.cells[0]))]
    with pytest.raises(InvalidInput, match="not cell"):
        store.add_readings(run_id, wrong_cell)
    store.set_state(run_id, "aborted")
    with pytest.raises(StateError, match="aborted"):
        store.add_readings(run_id, [reading_tuple(plan, 0)])
    assert store.reading_count(run_id) == 0


def test_unknown_ids(store, plan):
    with pytest.raises(NotFound, match="no plan with id 7"):
        store.get_plan(7)
    with pytest.raises(KeyError):  # NotFound is a KeyError
        store.create_run(7, "sim:fabric")
    run_id = running_run(store, plan)
    for call in (lambda: store.get_run(99), lambda: store.set_state(99, "paused"),
                 lambda: store.add_reading(99, **reading_args(plan, 0)), lambda: store.readings(99),
                 lambda: store.reading_count(99), lambda: store.measured_entries(99),
                 lambda: store.reading_arrays(99), lambda: store.add_event(99, "note"),
                 lambda: store.add_calibration(99, 10, 1, (1, 2, 3), 100), lambda: store.export_csv(99, "x.csv")):
        with pytest.raises(NotFound, match="no run with id 99"):
            call()
    assert store.get_run(run_id)["readings"] == 0
    with pytest.raises(InvalidInput):
        store.get_run("1")


def test_bad_readings_are_refused_and_nothing_is_stored(store, plan):
    run_id = running_run(store, plan)
    bad = [
        dict(counts=(1.0, math.nan, 3.0)), dict(counts=(1.0, 2.0)), dict(counts="rgb"), dict(dark=math.inf),
        dict(full_well=0), dict(exposure_ms=-1), dict(gain=0), dict(gain=1.5), dict(flags=-1), dict(time=math.nan),
        dict(pose_deg=[0, 10, 20]), dict(pose_deg=[0, math.nan, 20, 30]), dict(reflectance=(0.1, math.nan, 0.3)),
        dict(entry=True), dict(entry=-1), dict(entry=1.0), dict(entry=6),  # 6: not an entry of the plan
        dict(cell=int(plan.cells[1])),  # another entry's cell
    ]
    for overrides in bad:
        with pytest.raises(InvalidInput):
            store.add_reading(run_id, **reading_args(plan, 0, **overrides))
    assert store.reading_count(run_id) == 0
    # A Flag value and numpy numbers are fine.
    store.add_reading(run_id, **reading_args(plan, 0, flags=Flag.SATURATED, gain=np.int64(2),
                                             counts=np.array([1.0, 2.0, 3.0]), reflectance=None))
    r = store.readings(run_id)[0]
    assert r["flags"] == int(Flag.SATURATED) and r["gain"] == 2 and r["reflectance"] is None


def test_states(store, plan):
    run_id = store.create_run(store.add_plan(plan), "socket://127.0.0.1:7777")
    run = store.get_run(run_id)
    assert run["state"] == "created" and run["started"] is None and run["planned"] == N_ENTRIES
    with pytest.raises(StateError, match="created"):  # no readings before the run starts
        store.add_reading(run_id, **reading_args(plan, 0))
    with pytest.raises(InvalidInput, match="accepted: " + ", ".join(RunState)):
        store.set_state(run_id, "finished")
    with pytest.raises(StateError, match="cannot become completed"):
        store.set_state(run_id, "completed")
    store.set_state(run_id, "running")
    started = store.get_run(run_id)["started"]
    store.set_state(run_id, "paused", reason="operator")
    store.add_reading(run_id, **reading_args(plan, 0))  # a reading in flight when the pause came still lands
    store.set_state(run_id, "running")
    assert store.get_run(run_id)["started"] == started  # the first start is kept
    store.set_state(run_id, "completed")
    run = store.get_run(run_id)
    # the pause's reason went when the run ran again: a completed run has none
    assert run["state"] == "completed" and run["finished"] >= started and run["reason"] is None
    with pytest.raises(StateError, match="final"):
        store.set_state(run_id, "running")
    with pytest.raises(StateError):
        store.add_reading(run_id, **reading_args(plan, 1))
    states = [e["data"]["state"] for e in store.events(run_id) if e["kind"] == "state"]
    assert states == ["created", "running", "paused", "running", "completed"]
    # A failed run keeps its readings and may run again once the cause is fixed, or be aborted.
    other = store.create_run(store.get_run(run_id)["plan_id"], "sim:fabric")
    store.set_state(other, "running")
    store.add_reading(other, **reading_args(plan, 0))
    store.set_state(other, "failed", reason="DeviceTimeout: no reply")
    failed = store.get_run(other)
    assert failed["finished"] is not None and failed["reason"] == "DeviceTimeout: no reply"
    with pytest.raises(StateError):
        store.add_reading(other, **reading_args(plan, 1))
    store.set_state(other, "running", reason="resumed")
    assert store.get_run(other)["finished"] is None and store.measured_entries(other) == {int(plan.entry_ids[0])}
    store.set_state(other, "failed")
    store.set_state(other, "aborted")
    with pytest.raises(StateError, match="final"):
        store.set_state(other, "running")


def test_states_and_kinds_may_be_given_as_members_and_are_stored_as_text(store, plan):
    run_id = store.create_run(store.add_plan(plan), "sim:fabric")
    store.set_state(run_id, RunState.RUNNING)
    run = store.get_run(run_id)
    assert run["state"] == "running" and type(run["state"]) is str
    raw = store._conn().execute("SELECT state, typeof(state) FROM runs WHERE id = ?", (run_id,)).fetchone()
    assert raw == ("running", "text")
    event = store.events(run_id)[-1]
    assert event["kind"] == "state" and event["data"] == {"state": "running", "previous": "created", "reason": None}
    device = store.add_device(DeviceKind.SIMULATOR, {"material": "fabric"})
    assert store._conn().execute("SELECT kind, typeof(kind) FROM devices WHERE id = ?",
                                 (device,)).fetchone() == ("simulator", "text")


def test_bad_plans_and_runs_are_refused(store, plan):
    data = plan.to_dict()
    data["entries"][3]["cell"] = -1
    with pytest.raises(InvalidInput, match=r"entries\[3\]\.cell"):
        store.add_plan(data)
    plan_id = store.add_plan(plan)
    with pytest.raises(InvalidInput):
        store.create_run(plan_id, "")
    with pytest.raises(InvalidInput):
        store.create_run(plan_id, "sim:fabric", options={"x": math.nan})
    with pytest.raises(InvalidInput):
        store.create_run(plan_id, "sim:fabric", options=[1, 2])
    assert store.list_runs() == []
    assert [p["id"] for p in store.list_plans()] == [plan_id]

# --------------------------------------------------------------------------- reading back


def test_paging_and_arrays(store, plan):
    run_id = running_run(store, plan)
    order = list(range(25))[::-1]  # measured in any order: pages follow the reading ids
    for i in order:
        store.add_reading(run_id, **reading_args(plan, i, reflectance=None if i % 5 == 0 else (0.1 * i, 0.2, 0.3)))
    pages, after = [], 0
    while True:
        page = store.readings(run_id, after=after, limit=10)
        if not page:
            break
        pages.append(page)
        after = page[-1]["id"]
    assert [len(p) for p in pages] == [10, 10, 5]
    flat = [r for p in pages for r in p]
    assert [r["entry"] for r in flat] == [int(plan.entry_ids[i]) for i in order]
    assert [r["id"] for r in flat] == sorted(r["id"] for r in flat)
    with pytest.raises(InvalidInput):
        store.readings(run_id, limit=0)
    arrays = store.reading_arrays(run_id)
    assert arrays["cells"].dtype == np.int64 and arrays["reflectance"].shape == (25, 3)
    assert np.array_equal(arrays["cells"], plan.cells[order])
    assert np.array_equal(arrays["pose_deg"], plan.poses_deg[order])
    assert np.isnan(arrays["reflectance"][order.index(20)]).all()
    assert arrays["reflectance"][order.index(3)].tolist() == pytest.approx([0.3, 0.2, 0.3])
    assert store.get_run(run_id)["readings"] == 25 == store.reading_count(run_id)
    assert [r["readings"] for r in store.list_runs()] == [25]


def test_mark_interrupted(store, plan):
    plan_id = store.add_plan(plan)
    runs = [store.create_run(plan_id, "sim:fabric") for _ in range(4)]
    for run_id in runs[:3]:
        store.set_state(run_id, "running")
    store.set_state(runs[2], "paused")
    assert store.mark_interrupted() == [runs[0], runs[1]]
    assert [store.get_run(r)["state"] for r in runs] == ["interrupted", "interrupted", "paused", "created"]
    assert "service stopped" in store.get_run(runs[0])["reason"]
    assert store.mark_interrupted() == []
    store.set_state(runs[0], "running")  # an interrupted run resumes
    assert store.events(runs[0])[-2]["data"] == {"state": "interrupted", "previous": "running",
                                                "reason": store.get_run(runs[1])["reason"]}


def test_events_and_calibrations(store, plan):
    run_id = running_run(store, plan)
    service = store.add_event(None, "service", {"started": True})
    ids = [store.add_event(run_id, "progress", {"done": i}) for i in range(5)]
    assert store.events(run_id, after=ids[1], limit=2) == store.events(run_id)[-3:-1]
    everything = store.events()
    assert service in [e["id"] for e in everything] and everything[-1]["data"] == {"done": 4}
    with pytest.raises(InvalidInput):
        store.add_event(run_id, "progress", {"x": math.inf})
    with pytest.raises(InvalidInput):
        store.add_event(run_id, "")
    assert store.latest_calibration(run_id) is None
    store.add_calibration(run_id, 10.0, 1, (5e5, 5.1e5, 5.2e5), 100.0, time=1.0)
    second = store.add_calibration(run_id, 20.0, 2, (6e5, 6.1e5, 6.2e5), 101.0)
    latest = store.latest_calibration(run_id)
    assert latest["id"] == second and latest["ref"] == [6e5, 6.1e5, 6.2e5] and latest["gain"] == 2
    with pytest.raises(InvalidInput):
        store.add_calibration(run_id, 10.0, 1, (1.0, math.nan, 1.0), 100.0)

# --------------------------------------------------------------------------- devices


def test_devices_are_validated_and_listed(store):
    port = store.add_device("port", {"url": "/dev/ttyUSB0"})
    sim = store.add_device("simulator", {"material": "glossy-plastic", "noise": True, "speed": 0})
    assert [d["id"] for d in store.list_devices()] == [port, sim]
    assert store.get_device(sim)["kind"] == "simulator"
    with pytest.raises(NotFound, match="no device with id 99"):
        store.get_device(99)
    with pytest.raises(InvalidInput, match="kind 'usb'"):
        store.add_device("usb", {"url": "x"})
    with pytest.raises(InvalidInput, match="'url'"):
        store.add_device("port", {"path": "/dev/ttyUSB0"})
    with pytest.raises(InvalidInput, match="JSON object"):
        store.add_device("port", "/dev/ttyUSB0")
