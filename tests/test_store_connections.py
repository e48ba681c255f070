"""The store's connections: WAL and full sync on every connection, one per thread, readers in other processes."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
import threading

import pytest

from gonio.acquisition.store import BUSY_TIMEOUT_S, DuplicateReading, Store, StoreError

import store_support
from store_support import reading_args, running_run

plan, store = store_support.plan, store_support.store  # the fixtures


def test_wal_mode_full_sync_and_busy_timeout(tmp_path, store):
    assert store.journal_mode() == "wal"
    conn = sqlite3.connect(tmp_path / "gonio.db")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # persistent in the file
    conn.close()
    assert store._conn().execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert store._conn().execute("PRAGMA busy_timeout").fetchone()[0] == BUSY_TIMEOUT_S * 1000 > 0
    assert store._conn().execute("PRAGMA foreign_keys").fetchone()[0] == 1


def test_each_thread_has_its_own_connection(store):
    seen = []
    thread = threading.Thread(target=lambda: seen.append(store._conn()))
    thread.start()
    thread.join(60)
    assert seen and seen[0] is not store._conn() and store._conn() is store._conn()


def test_closed_store_refuses(tmp_path):
    s = Store(tmp_path / "s.db")
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.list_runs()


CHILD = textwrap.dedent("""
    import json, sys
    from gonio.acquisition.store import Store
    path, run_id, args = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3])
    with Store(path, read_only=not args) as s:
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
        # A read-only store in another process sees what this writer committed ...
        seen = subprocess.run([sys.executable, "-c", CHILD, str(path), str(run_id), "{}"], capture_output=True,
                              text=True, timeout=60)
        assert seen.returncode == 0, seen.stderr
        assert json.loads(seen.stdout) == [int(plan.entry_ids[0])]
    # ... and an open read-only store sees what a writer in another process wrote (one writer at a time).
    with Store(path, read_only=True) as s:
        assert s.reading_count(run_id) == 1
        args = reading_args(plan, 1)
        args["pose_deg"] = [float(a) for a in args["pose_deg"]]
        child = subprocess.run([sys.executable, "-c", CHILD, str(path), str(run_id), json.dumps(args)],
                               capture_output=True, text=True, timeout=60)
        assert child.returncode == 0, child.stderr
        assert s.reading_count(run_id) == 2
        last = s.readings(run_id)[-1]
        assert last["id"] == int(child.stdout) and last["entry"] == args["entry"]
        assert last["counts"] == list(args["counts"])


def test_threads_share_a_store(store, plan):
    run_id = running_run(store, plan)
    errors, done = [], threading.Event()

    def writer(rows):
        try:
            for i in rows:
                store.add_reading(run_id, **reading_args(plan, i))
                store.add_event(run_id, "progress", {"entry": int(plan.entry_ids[i])})
        except Exception as error:  # reported below
            errors.append(error)

    def reader():
        try:
            while not done.is_set():
                n = store.reading_count(run_id)
                assert len(store.readings(run_id, limit=1000)) >= n
                store.get_run(run_id)
                store.events(run_id)
        except Exception as error:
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


def test_closing_the_store_while_another_thread_writes_stops_that_thread_cleanly(tmp_path, plan):
    # The online reconstruction writes its events from its own thread; a caller closing the store
    # meanwhile must not close the connection under a running statement (SQLite crashes then): the
    # thread finishes what it was doing and its next use raises StoreError.
    store = Store(tmp_path / "gonio.db")
    run_id = store.create_run(store.add_plan(plan), "sim:fabric")
    started, outcome = threading.Event(), []

    def write_events():
        try:
            while True:
                store.add_event(run_id, "note", {"text": "x" * 200})
                started.set()
        except StoreError as error:
            outcome.append(error)

    writer = threading.Thread(target=write_events)
    writer.start()
    assert started.wait(10)
    store.close()
    writer.join(10)
    assert not writer.is_alive() and outcome and "closed" in str(outcome[0])
    with Store(tmp_path / "gonio.db") as again:  # every event it stored is there, the file intact
        assert len(again.events(run_id)) > 0
