"""The sample store: durability, the schema, refusals, paging, exports and concurrent use."""

from __future__ import annotations

import csv
import json
import math
import sqlite3
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest

from gonio.acquisition.plan import Plan, _checked_degrees
from gonio.acquisition.store import (SCHEMA_VERSION, STATES, DuplicateReading, InvalidInput, NotFound,
                                     StateError, Store, StoreError)
from gonio.devices.protocol import Flag
from gonio.devices.rig_model import RigModel

N_ENTRIES = 60


@pytest.fixture(scope="module")
def plan():
    """A small valid plan built directly (no full-grid estimate needed)."""
    rig = RigModel.default()
    candidates = np.arange(500_000, 560_000, 37)
    poses, ok = rig.poses_for_cells(candidates)
    cells, poses = candidates[ok][:N_ENTRIES], poses[ok][:N_ENTRIES]
    deg, kept = _checked_degrees(rig, cells, poses)
    assert kept.all()
    return Plan(rate=0.05, seed=0, block=(10, 10, 10), rig=rig.as_dict(), exposure_ms=10.0, readout_ms=50.0,
                counts={"valid": 1_111_432, "sampled": N_ENTRIES, "planned": N_ENTRIES, "unreachable": 0},
                estimated_seconds=100.0, full_grid_seconds=1e5,
                travel_saved={"random_order_seconds": 200.0, "planned_seconds": 90.0, "seconds": 110.0,
                              "fraction": 0.55},
                entry_ids=np.arange(N_ENTRIES, dtype=np.int64) * 2 + 5,  # identities need not be 0..n-1
                cells=cells.astype(np.int64), poses_deg=deg, created="2025-01-01T00:00:00+00:00")


@pytest.fixture()
def store(tmp_path):
    with Store(tmp_path / "gonio.db") as s:
        yield s


def reading_args(plan, i, **overrides):
    """Keyword arguments of ``add_reading`` for plan entry ``i``."""
    args = dict(entry=int(plan.entry_ids[i]), cell=int(plan.cells[i]), pose_deg=list(plan.poses_deg[i]),
                counts=(1000.0 + i, 2000.0 + i, 3000.0 + i), dark=100.0, full_well=1e6, exposure_ms=10.0, gain=1,
                flags=0, time=1_700_000_000.0 + i, reflectance=(0.1 * i, 0.2, 0.3))
    args.update(overrides)
    return args


def running_run(store, plan):
    run_id = store.create_run(store.add_plan(plan), "sim:glossy-plastic", reference="glossy-plastic",
                              options={"exposure_ms": 10})
    store.set_state(run_id, "running")
    return run_id


# --------------------------------------------------------------------------- file and schema


def test_wal_mode_and_schema(tmp_path, store):
    assert store.journal_mode() == "wal"
    assert store.schema_version() == SCHEMA_VERSION == 2
    conn = sqlite3.connect(tmp_path / "gonio.db")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # persistent in the file
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"meta", "plans", "runs", "readings", "events", "calibrations", "devices"} <= tables
    conn.close()
    assert store._conn().execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert store._conn().execute("PRAGMA busy_timeout").fetchone()[0] > 0


def test_newer_schema_is_refused(tmp_path):
    path = tmp_path / "new.db"
    Store(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"schema version 3.*version 2"):
        Store(path)


def test_version_1_file_is_migrated_with_its_runs_kept(tmp_path, plan):
    path = tmp_path / "v1.db"
    with Store(path) as store:
        run_id = store.create_run(store.add_plan(plan), "socket://127.0.0.1:1")
    conn = sqlite3.connect(path)  # make it the file a version 1 gonio wrote
    conn.execute("DROP TABLE devices")
    conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with Store(path) as store:
        assert store.schema_version() == 2
        assert store.get_run(run_id)["device"] == "socket://127.0.0.1:1"
        assert store.list_devices() == []
        device = store.add_device("port", {"url": "socket://127.0.0.1:1"})
        assert store.get_device(device)["spec"] == {"url": "socket://127.0.0.1:1"}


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


def test_files_that_are_not_stores(tmp_path):
    other = tmp_path / "other.db"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE things (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="not a gonio store"):
        Store(other)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database, it is text " * 100)
    with pytest.raises(StoreError, match="not a gonio store"):
        Store(junk)
    with pytest.raises(StoreError, match="does not exist"):
        Store(tmp_path / "missing" / "x.db")
    with pytest.raises(StoreError, match="folder"):
        Store(tmp_path)


def test_closed_store_refuses(tmp_path):
    s = Store(tmp_path / "s.db")
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.list_runs()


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


CHILD = textwrap.dedent("""
    import json, sys
    from gonio.acquisition.store import Store
    path, run_id, args = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3])
    with Store(path) as s:
        if args:
            print(s.add_reading(run_id, **args))
        else:
            print(json.dumps(sorted(s.measured_entries(run_id))))
""")


def test_a_reading_from_another_process_is_visible(tmp_path, plan):
    path = tmp_path / "s.db"
    with Store(path) as s:
        run_id = running_run(s, plan)
        s.add_reading(run_id, **reading_args(plan, 0))
        # The other process sees what this one committed ...
        seen = subprocess.run([sys.executable, "-c", CHILD, str(path), str(run_id), "{}"], capture_output=True,
                              text=True, timeout=60)
        assert seen.returncode == 0, seen.stderr
        assert json.loads(seen.stdout) == [int(plan.entry_ids[0])]
        # ... and this open store sees what the other process wrote.
        args = reading_args(plan, 1)
        args["pose_deg"] = [float(a) for a in args["pose_deg"]]
        child = subprocess.run([sys.executable, "-c", CHILD, str(path), str(run_id), json.dumps(args)],
                               capture_output=True, text=True, timeout=60)
        assert child.returncode == 0, child.stderr
        assert s.reading_count(run_id) == 2
        last = s.readings(run_id)[-1]
        assert last["id"] == int(child.stdout) and last["entry"] == args["entry"]
        assert last["counts"] == list(args["counts"])


# --------------------------------------------------------------------------- refusals


def test_duplicate_reading_keeps_the_first(store, plan):
    run_id = running_run(store, plan)
    first = store.add_reading(run_id, **reading_args(plan, 4))
    with pytest.raises(DuplicateReading) as info:
        store.add_reading(run_id, **reading_args(plan, 4, counts=(9.0, 9.0, 9.0)))
    assert info.value.existing_id == first and info.value.entry == int(plan.entry_ids[4])
    assert store.reading_count(run_id) == 1
    assert store.readings(run_id)[0]["counts"] == [1004.0, 2004.0, 3004.0]


ARG_ORDER = ("entry", "cell", "pose_deg", "counts", "dark", "full_well", "exposure_ms", "gain", "flags", "time",
             "reflectance")


def reading_tuple(plan, i, **overrides):
    args = reading_args(plan, i, **overrides)
    return tuple(args[name] for name in ARG_ORDER)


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
    with pytest.raises(InvalidInput, match="accepted: " + ", ".join(STATES)):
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
    assert run["state"] == "completed" and run["finished"] >= started and run["reason"] == "operator"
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


def test_exports(store, plan, tmp_path):
    run_id = running_run(store, plan)
    for i in range(6):
        store.add_reading(run_id, **reading_args(plan, i, reflectance=None if i == 2 else (0.1 * i, 0.2, 1 / 3)))
    store.export_csv(run_id, tmp_path / "run.csv")
    with open(tmp_path / "run.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    expected = store.readings(run_id)
    for row, r in zip(rows, expected):
        assert int(row["entry"]) == r["entry"] and int(row["cell"]) == r["cell"]
        assert [float(row[k]) for k in ("la", "le", "sa", "se")] == r["pose_deg"]  # exact
        assert [float(row[k]) for k in "rgb"] == r["counts"]
        if r["reflectance"] is None:
            assert row["reflectance_r"] == row["reflectance_g"] == ""
        else:
            assert float(row["reflectance_b"]) == 1 / 3
    store.export_npz(run_id, tmp_path / "run.npz")
    with np.load(tmp_path / "run.npz") as data:
        arrays = store.reading_arrays(run_id)
        assert int(data["run_id"]) == run_id
        for key, value in arrays.items():
            np.testing.assert_array_equal(data[key], value)
    assert not list(tmp_path.glob(".*tmp"))


# --------------------------------------------------------------------------- threads


def test_threads_share_a_store(store, plan):
    run_id = running_run(store, plan)
    errors, done = [], threading.Event()

    def writer(rows):
        try:
            for i in rows:
                store.add_reading(run_id, **reading_args(plan, i))
                store.add_event(run_id, "progress", {"entry": int(plan.entry_ids[i])})
        except Exception as error:  # noqa: BLE001 - reported below
            errors.append(error)

    def reader():
        try:
            while not done.is_set():
                n = store.reading_count(run_id)
                assert len(store.readings(run_id, limit=1000)) >= n
                store.get_run(run_id)
                store.events(run_id)
        except Exception as error:  # noqa: BLE001
            errors.append(error)

    writers = [threading.Thread(target=writer, args=(range(k, 48, 4),)) for k in range(4)]
    readers = [threading.Thread(target=reader) for _ in range(2)]
    for t in writers + readers:
        t.start()
    for t in writers:
        t.join(60)
    done.set()
    for t in readers:
        t.join(60)
    assert errors == []
    assert store.reading_count(run_id) == 48
    assert store.measured_entries(run_id) == {int(e) for e in plan.entry_ids[:48]}

    # Two threads racing for the same entry: exactly one reading is stored.
    outcomes = []

    def racer(value):
        try:
            outcomes.append(store.add_reading(run_id, **reading_args(plan, 50, counts=(value, value, value))))
        except DuplicateReading as error:
            outcomes.append(error)

    racers = [threading.Thread(target=racer, args=(float(v),)) for v in range(4)]
    for t in racers:
        t.start()
    for t in racers:
        t.join(60)
    assert sum(isinstance(o, int) for o in outcomes) == 1
    assert sum(isinstance(o, DuplicateReading) for o in outcomes) == 3
    assert store.reading_count(run_id) == 49
