"""The store's file: the schema a new file gets, migrating an older file, refusing files that are not stores.

``data/store_v2.sql`` is a small store written by gonio's version 2 schema
(runs left interrupted, paused and created, readings with and without reflectance, a
calibration, run and service events, a device of each kind), dumped as SQL
text by ``tests/data/make_store_v2.py`` at commit 40d699d (``git show
40d699d:tests/data/make_store_v2.py``; run there, before the store
became a package); ``data/store_v2_run1.csv`` is its run 1 exported by the
same commit.  Today's gonio (schema version 3) migrates it when a writer
opens it; ``test_store_migration.py`` checks the migration on a store made
by the version 2 code itself.
"""

from __future__ import annotations

import sqlite3

import pytest

from gonio.acquisition.states import RunState
from gonio.acquisition.store import SCHEMA_VERSION, DeviceKind, Store, StoreError

import store_support
from store_support import v2_file


def schema_of(path):
    """``{name: (type, table, SQL with whitespace collapsed)}`` of every table and index in the file."""
    conn = sqlite3.connect(path)
    rows = conn.execute("SELECT type, name, tbl_name, sql FROM sqlite_master").fetchall()
    conn.close()
    return {name: (kind, table, None if sql is None else " ".join(sql.split())) for kind, name, table, sql in rows}

plan, store = store_support.plan, store_support.store  # the fixtures


def dump_of(path):
    conn = sqlite3.connect(path)
    lines = list(conn.iterdump())
    conn.close()
    return lines


def test_new_file_has_the_schema(tmp_path, store):
    assert store.schema_version() == SCHEMA_VERSION == 3
    conn = sqlite3.connect(tmp_path / "gonio.db")
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"meta", "plans", "runs", "readings", "events", "calibrations", "devices"} <= tables
    conn.close()


def columns_of(path, table):
    conn = sqlite3.connect(path)
    found = conn.execute(f"PRAGMA table_info({table})").fetchall()
    conn.close()
    return found


def test_a_new_file_has_the_tables_of_a_version_2_file_plus_the_sigma_columns(tmp_path):
    """Same tables, constraints and indexes as the file version 2 wrote (whitespace aside); readings has
    the three sigma columns more, at the end, as a migrated version 2 file has them."""
    Store(tmp_path / "new.db").close()
    new, old = schema_of(tmp_path / "new.db"), schema_of(v2_file(tmp_path / "v2.db"))
    assert new.keys() == old.keys()
    assert {k: v for k, v in new.items() if k != "readings"} == {k: v for k, v in old.items() if k != "readings"}
    assert new["readings"][2] == old["readings"][2].replace(
        "reflectance_b REAL, UNIQUE", "reflectance_b REAL, sigma_r REAL, sigma_g REAL, sigma_b REAL, UNIQUE")
    Store(tmp_path / "v2.db").close()  # a writer migrates it
    assert columns_of(tmp_path / "v2.db", "readings") == columns_of(tmp_path / "new.db", "readings")
    assert [c[1] for c in columns_of(tmp_path / "new.db", "readings")][-6:] == [
        "reflectance_r", "reflectance_g", "reflectance_b", "sigma_r", "sigma_g", "sigma_b"]
    # The CHECK lists are the vocabularies, in order; a new state or kind needs a new schema version.
    assert "CHECK (state IN ({}))".format(", ".join(f"'{s}'" for s in RunState)) in new["runs"][2]
    assert "CHECK (kind IN ({}))".format(", ".join(f"'{k}'" for k in DeviceKind)) in new["devices"][2]


def test_a_version_2_file_is_migrated_and_reads_back(tmp_path):
    path = v2_file(tmp_path / "v2.db")
    with Store(path) as store:
        assert store.schema_version() == 3
        runs = store.list_runs()
        assert [(r["id"], r["state"], r["readings"], r["planned"]) for r in runs] == [
            (1, "interrupted", 3, 4), (2, "paused", 0, 4), (3, "created", 0, 4)]
        assert runs[0]["reason"] == "the service stopped while the run was running"
        assert runs[0]["options"] == {"exposure_ms": 10} and runs[0]["reference"] == "glossy-plastic"
        assert runs[1]["reason"] == "operator" and runs[1]["started"] is not None
        assert [(d["kind"], d["spec"]) for d in store.list_devices()] == [
            ("port", {"url": "socket://127.0.0.1:7777"}),
            ("simulator", {"material": "glossy-plastic", "noise": True, "speed": 0})]
        readings = store.readings(1)
        assert [r["entry"] for r in readings] == [5, 7, 9] and readings[1]["reflectance"] is None
        assert readings[2]["reflectance"] == [0.2, 0.2, 1 / 3] and readings[2]["flags"] == 2
        assert [r["sigma"] for r in readings] == [None, None, None]  # unknown: version 2 had none
        assert store.latest_calibration(1)["ref"] == [5e5, 5.1e5, 5.2e5]
        states = [(e["data"]["previous"], e["data"]["state"]) for e in store.events(1) if e["kind"] == "state"]
        assert states == [(None, "created"), ("created", "running"), ("running", "interrupted")]
        assert [e["data"] for e in store.events() if e["run_id"] is None] == [{"started": True}]
        assert store.measured_entries(1) == {5, 7, 9}
    before = dump_of(path)
    Store(path).close()
    assert dump_of(path) == before  # opening a version 3 file writes nothing


def test_a_version_2_file_goes_on_where_it_stopped(tmp_path):
    path = v2_file(tmp_path / "v2.db")
    with Store(path) as store:
        store.set_state(1, RunState.RUNNING, reason="resumed")
        plan = store.get_plan(1)
        last = plan["entries"][3]
        reading = store.add_reading(1, last["entry"], last["cell"], last["pose_deg"], (1.0, 2.0, 3.0), 100.0, 1e6,
                                    10.0, 1, 0, 1_700_000_010.0)
        assert reading == 4 and store.measured_entries(1) == {5, 7, 9, last["entry"]}
        store.set_state(1, RunState.COMPLETED)
        assert store.get_run(1)["finished"] is not None
        assert store.add_device(DeviceKind.PORT, {"url": "/dev/ttyUSB0"}) == 3
    with Store(path) as store:
        assert store.get_run(1)["state"] == "completed" and store.reading_count(1) == 4


def test_newer_schema_is_refused(tmp_path):
    path = tmp_path / "new.db"
    Store(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"schema version 4.*version 3"):
        Store(path)


def v1_file(path, plan):
    """``path``, made a store as a version 1 gonio wrote it, with one run; the run's id."""
    with Store(path) as store:
        run_id = store.create_run(store.add_plan(plan), "socket://127.0.0.1:1")
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE devices")
    for column in ("sigma_r", "sigma_g", "sigma_b"):
        conn.execute(f"ALTER TABLE readings DROP COLUMN {column}")
    conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    return run_id


def test_version_1_file_is_migrated_with_its_runs_kept(tmp_path, plan):
    path = tmp_path / "v1.db"
    run_id = v1_file(path, plan)
    with Store(path) as store:
        assert store.schema_version() == 3  # both steps, in one transaction
        assert [c[1] for c in columns_of(path, "readings")][-3:] == ["sigma_r", "sigma_g", "sigma_b"]
        assert store.get_run(run_id)["device"] == "socket://127.0.0.1:1"
        assert store.list_devices() == []
        device = store.add_device("port", {"url": "socket://127.0.0.1:1"})
        assert store.get_device(device)["spec"] == {"url": "socket://127.0.0.1:1"}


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


def test_a_read_only_store_opens_only_a_store_of_todays_schema_and_changes_nothing(tmp_path, plan):
    missing = tmp_path / "missing.db"
    with pytest.raises(StoreError, match=r"missing.db: no such file \(a read-only store opens an existing store\)$"):
        Store(missing, read_only=True)
    assert sorted(tmp_path.iterdir()) == []  # nothing created, not even a lock file
    empty = tmp_path / "empty.db"
    empty.touch()
    with pytest.raises(StoreError, match=r"an empty file, not a gonio store \(a read-only store does not create one"):
        Store(empty, read_only=True)
    assert empty.read_bytes() == b""
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database, it is text " * 100)
    with pytest.raises(StoreError, match="not a gonio store"):
        Store(junk, read_only=True)
    old = tmp_path / "v1.db"
    run_id = v1_file(old, plan)
    before = old.read_bytes()
    with pytest.raises(StoreError, match=r"schema version 1, older than 3; a read-only store does not migrate it: "
                                         r"open it once as a writer \(Store\(path\)\) to migrate it"):
        Store(old, read_only=True)
    assert old.read_bytes() == before
    Store(old).close()  # a writer migrates it; then it opens read-only
    with Store(old, read_only=True) as reader:
        assert reader.schema_version() == 3 and reader.get_run(run_id)["state"] == "created"
    conn = sqlite3.connect(old)
    conn.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"schema version 4.*version 3"):
        Store(old, read_only=True)
