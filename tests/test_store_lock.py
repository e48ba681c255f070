"""One writer process per store: the writer lock, read-only stores, and a second writer that changes nothing.

Every holder and every second writer is a real process (``python -c`` or
``python -m gonio``); a killed holder is killed with SIGKILL.
"""

from __future__ import annotations

import gc
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from gonio.acquisition.store import ReadOnlyStore, Store, StoreError, StoreLocked
from gonio.acquisition.store.lock import lock_path, read_holder
from gonio.sim.launch import start_simulator, stop_simulator

import store_support
from store_support import reading_args, reading_tuple, running_run, small_plan

plan = store_support.plan  # the fixture

#: Process A: opens the store as a writer, starts run argv[2], then stores each reading given on stdin.
HOLDER = textwrap.dedent("""
    import json, sys
    from gonio.acquisition.store import Store
    store = Store(sys.argv[1])
    run_id = int(sys.argv[2])
    store.set_state(run_id, "running")
    print("ready", flush=True)
    for line in sys.stdin:  # until the test closes stdin (or kills this process)
        print(store.add_reading(run_id, **json.loads(line)), flush=True)
    store.close()
""")

#: Process B: tries to open the store argv[1] as a writer and says what happened.
SECOND_WRITER = textwrap.dedent("""
    import sys
    from gonio.acquisition.store import Store
    try:
        Store(sys.argv[1]).close()
        print("opened")
    except Exception as error:
        print(f"{type(error).__name__}: {error}")
""")

#: A writer that forks; the child tries to write through the inherited store, then lives on after its parent.
FORKING_WRITER = textwrap.dedent("""
    import os, sys, time
    from gonio.acquisition.store import Store
    path, report = sys.argv[1], sys.argv[2]
    store = Store(path)
    child = os.fork()
    if child == 0:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)  # let go of the pipes, so that the test sees the parent end
        os.dup2(devnull, 2)
        try:
            store.add_event(None, "from the child")
            outcome = "wrote"
        except Exception as error:
            outcome = f"{type(error).__name__}: {error}"
        with open(report + ".part", "w") as f:
            f.write(outcome)
        os.rename(report + ".part", report)
        time.sleep(60)
        os._exit(0)
    print(child, flush=True)
    while not os.path.exists(report):
        time.sleep(0.01)
    os._exit(0)  # ends without closing its store; the child lives on
""")


def json_reading(plan, i):
    """``reading_args`` of entry ``i`` as JSON can carry them."""
    args = reading_args(plan, i)
    args["pose_deg"] = [float(a) for a in args["pose_deg"]]
    return args


def second_writer(path):
    """What another process gets when it opens ``path`` as a writer: ``"opened"`` or ``"Error: message"``."""
    result = subprocess.run([sys.executable, "-c", SECOND_WRITER, str(path)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


@pytest.fixture
def holder(tmp_path, plan):
    """``(process A, store path, run id)``: A holds the store as its writer, with the run ``running``."""
    path = tmp_path / "gonio.db"
    with Store(path) as store:
        run_id = store.create_run(store.add_plan(plan), "sim:glossy-plastic")
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(path), str(run_id)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        yield proc, path, run_id
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def store_reading(proc, plan, i):
    """Have process A store the reading of entry ``i``; its id."""
    proc.stdin.write(json.dumps(json_reading(plan, i)) + "\n")
    proc.stdin.flush()
    return int(proc.stdout.readline())


def test_a_second_writer_is_refused_at_once_naming_the_holder_and_the_live_run_goes_on(holder, plan):
    proc, path, run_id = holder
    ids = [store_reading(proc, plan, i) for i in range(3)]
    t0 = time.monotonic()
    with pytest.raises(StoreLocked) as info:
        Store(path)
    assert time.monotonic() - t0 < 5  # refused, not waited for
    message = str(info.value)
    assert message.startswith(f"store {path} is in use by pid {proc.pid} (python -c {path} {run_id}) since ")
    assert re.search(r" since \d\d:\d\d:\d\d; one process writes a store at a time: stop that process, or open "
                     r"the store read-only \(Store\(path, read_only=True\)\)$", message)
    assert info.value.path == path and info.value.holder["pid"] == proc.pid
    assert info.value.holder["argv"] == ["-c", str(path), str(run_id)]
    # another process is refused the same way
    assert second_writer(path) == f"StoreLocked: {message}"

    # The refused writers changed nothing: A's run is running, and A goes on storing readings.
    with Store(path, read_only=True) as reader:
        run = reader.get_run(run_id)
        assert run["state"] == "running" and run["readings"] == 3 and run["reason"] is None
        assert [r["id"] for r in reader.readings(run_id)] == ids
        assert reader.measured_entries(run_id) == {int(e) for e in plan.entry_ids[:3]}
        ids.append(store_reading(proc, plan, 3))
        assert reader.reading_count(run_id) == 4  # a reader sees A's commits as they come
        assert [e["data"]["state"] for e in reader.events(run_id) if e["kind"] == "state"] == ["created", "running"]

    # A killed with SIGKILL: the kernel dropped its lock, its record is left behind and does not block.
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert read_holder(lock_path(path))["pid"] == proc.pid
    with Store(path) as store:
        assert read_holder(lock_path(path))["pid"] == os.getpid()
        assert store.mark_interrupted() == [run_id]
        run = store.get_run(run_id)
        assert run["state"] == "interrupted" and run["readings"] == 4
        assert [r["id"] for r in store.readings(run_id)] == ids


def test_gonio_serve_on_a_store_in_use_stops_with_one_line_and_changes_nothing(holder, tmp_path):
    proc, path, run_id = holder
    served = subprocess.run([sys.executable, "-m", "gonio", "serve", "--db", str(path), "--port", "0"],
                            capture_output=True, text=True, timeout=120)
    assert served.returncode == 2 and served.stdout == ""
    assert re.fullmatch(rf"gonio: error: store {re.escape(str(path))} is in use by pid {proc.pid} \(python -c "
                        r".*\) since \d\d:\d\d:\d\d; one process writes a store at a time: .*\n", served.stderr)
    assert not path.with_name(path.name + ".token").exists()  # refused before it made anything
    with Store(path, read_only=True) as reader:
        assert reader.get_run(run_id)["state"] == "running"


def test_a_holder_that_closes_lets_the_next_writer_in(holder, plan):
    proc, path, run_id = holder
    store_reading(proc, plan, 0)
    proc.stdin.close()  # A closes its store and exits
    assert proc.wait(60) == 0
    assert lock_path(path).read_bytes() == b""  # a closed store leaves no owner named
    assert second_writer(path) == "opened"
    with Store(path) as store:
        assert store.mark_interrupted() == [run_id]  # A left it running: it ended without finishing it


def test_writer_stores_in_one_process_share_the_lock(tmp_path, plan):
    path = tmp_path / "gonio.db"
    (tmp_path / "sub").mkdir()
    first = Store(path)
    second = Store(tmp_path / "sub" / ".." / "gonio.db")  # the same file spelled another way
    run_id = running_run(first, plan)
    second.add_reading(run_id, **reading_args(plan, 0))
    first.add_reading(run_id, **reading_args(plan, 1))
    assert second_writer(path).startswith(f"StoreLocked: store {path} is in use by pid {os.getpid()} (")
    first.close()
    second.add_reading(run_id, **reading_args(plan, 2))  # still this process's lock
    assert second_writer(path).startswith("StoreLocked: ")
    second.close()
    assert second_writer(path) == "opened"

    # A writer store that is garbage collected lets go of its share too.
    third = Store(path)
    assert third.reading_count(run_id) == 3
    assert second_writer(path).startswith("StoreLocked: ")
    del third
    gc.collect()
    assert second_writer(path) == "opened"


def test_a_stale_lock_file_naming_a_dead_process_does_not_block(tmp_path, plan):
    path = tmp_path / "gonio.db"
    Store(path).close()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          timeout=60)
    dead_pid = int(dead.stdout)
    stale = {"pid": dead_pid, "host": os.uname().nodename, "argv": ["gonio", "serve"], "started": 1.0}
    lock_path(path).write_text(json.dumps(stale))
    with Store(path) as store:
        assert read_holder(lock_path(path))["pid"] == os.getpid()
        store.add_plan(plan)
    assert second_writer(path) == "opened"


def test_a_forked_child_does_not_keep_the_lock_nor_write(tmp_path):
    path, report = tmp_path / "gonio.db", tmp_path / "child.txt"
    parent = subprocess.run([sys.executable, "-c", FORKING_WRITER, str(path), str(report)], capture_output=True,
                            text=True, timeout=60)
    assert parent.returncode == 0, parent.stderr
    child = int(parent.stdout)
    try:
        os.kill(child, 0)  # the child outlives its parent ...
        with Store(path) as store:  # ... and does not hold the lock
            assert store.events() == []
        outcome = report.read_text()
        assert outcome.startswith(f"StoreError: store {path} was opened as a writer by process ")
        assert f"this process (pid {child}, forked from it) does not hold its writer lock" in outcome
    finally:
        os.kill(child, signal.SIGKILL)


#: Store's methods that only read; every other public method writes (checked below, so a new one is not missed).
READS = {"get_plan", "list_plans", "get_device", "list_devices", "get_run", "list_runs", "measured_entries",
         "reading_count", "readings", "reading_arrays", "reading_rows", "export_csv", "export_npz",
         "latest_calibration", "calibrations", "last_event_id", "events", "schema_version", "journal_mode", "close",
         "release_thread"}


def test_a_read_only_store_refuses_every_write_and_leaves_the_file_as_it_was(tmp_path, plan):
    path = tmp_path / "gonio.db"
    with Store(path) as store:
        run_id = running_run(store, plan)
        store.add_reading(run_id, **reading_args(plan, 0))
        plan_id = store.get_run(run_id)["plan_id"]
    lock_path(path).unlink()
    before = path.read_bytes()
    writes = {
        "add_plan": (plan,),
        "add_device": ("port", {"url": "socket://127.0.0.1:1"}),
        "create_run": (plan_id, "sim:glossy-plastic"),
        "set_state": (run_id, "paused"),
        "mark_interrupted": (),
        "add_reading": (run_id, *reading_tuple(plan, 1)),
        "add_readings": (run_id, [reading_tuple(plan, 1), reading_tuple(plan, 2)]),
        "add_calibration": (run_id, 10.0, 1, (1.0, 2.0, 3.0), 100.0),
        "add_event": (run_id, "note", {"text": "hello"}),
    }
    public = {name for name in dir(Store) if not name.startswith("_") and callable(getattr(Store, name))}
    assert public - READS == set(writes)
    with Store(path, read_only=True) as reader:
        for name, args in writes.items():
            with pytest.raises(ReadOnlyStore) as info:
                getattr(reader, name)(*args)
            assert str(info.value) == (f"store {path} is open read-only: it refuses every write, and wrote nothing; "
                                       "open it as a writer (Store(path), one process at a time) to change it")
        run = reader.get_run(run_id)
        assert run["state"] == "running" and run["readings"] == 1 and reader.list_devices() == []
        reader.export_csv(run_id, tmp_path / "run.csv")  # reads work, exports too
        assert len((tmp_path / "run.csv").read_text().splitlines()) == 2
    assert path.read_bytes() == before
    wal = path.with_name(path.name + "-wal")
    assert not wal.exists() or wal.stat().st_size == 0
    assert not lock_path(path).exists()  # a reader takes no lock


def test_a_second_gonio_acquire_on_the_same_store_is_refused_and_the_first_run_completes(tmp_path):
    planned = 30
    small_plan(planned).save(tmp_path / "plan.json")
    db = tmp_path / "runs.sqlite"
    sim, url = start_simulator("glossy-plastic", "--speed", "0.3")  # about 4 readings a second
    try:
        command = [sys.executable, "-m", "gonio", "acquire", "--device", url, "--plan", str(tmp_path / "plan.json"),
                   "--db", str(db)]
        first = subprocess.Popen([*command, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 120
            while True:  # until the first run is running with a reading stored
                assert first.poll() is None and time.monotonic() < deadline, "the first run did not get going"
                if db.is_file():
                    try:
                        with Store(db, read_only=True) as reader:
                            if [(r["state"], r["readings"] > 0) for r in reader.list_runs()] == [("running", True)]:
                                break
                    except Exception:  # the first process is still creating the file
                        pass
                time.sleep(0.1)
            second = subprocess.run(command, capture_output=True, text=True, timeout=120)
            assert first.poll() is None, "the first run ended before the second command did"
            with Store(db, read_only=True) as reader:  # the second made no plan or run and changed nothing
                assert len(reader.list_plans()) == 1
                assert [r["state"] for r in reader.list_runs()] == ["running"]
            out, err = first.communicate(timeout=300)
        finally:
            if first.poll() is None:
                first.kill()
                first.wait()
    finally:
        stop_simulator(sim)
    assert second.returncode == 2, second.stderr
    assert second.stderr.count("\n") == 1 and "Traceback" not in second.stderr, second.stderr
    assert second.stderr.startswith(f"gonio: error: store {db} is in use by pid {first.pid} "
                                    f"(gonio acquire --device {url} --plan "), second.stderr
    assert first.returncode == 0, err
    record = json.loads(out)
    assert record["state"] == "completed" and record["readings"] == record["planned"] == planned
    with Store(db, read_only=True) as reader:
        (run,) = reader.list_runs()
        assert run["state"] == "completed" and run["readings"] == planned and run["reason"] is None
        assert len(reader.measured_entries(run["id"])) == planned
        states = [e["data"]["state"] for e in reader.events(run["id"]) if e["kind"] == "state"]
        assert states == ["created", "running", "completed"]


def test_a_file_that_is_not_a_store_is_refused_before_any_sidecar_file_is_made(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a database\n")
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for path, why in ((text, "not an SQLite file"), (fifo, "not a regular file")):
        with pytest.raises(StoreError, match=why):
            Store(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "pipe"]
    assert text.read_text() == "not a database\n"
