"""A resumed run measures exactly the entries it has no reading of, and its progress never passes the plan.

The store keeps the first reading of an entry and skips a second one
silently (so that a batch retried after a crash does not fail), so a run
that measured its stored entries again would still end with one reading per
entry: what gives it away is what was *measured* after the resume (the
readings committed and the listener's events), the counter of readings done
and the time it took.  Each test stops a run part-way in a different way, on
a real simulator process and a real SQLite file, resumes it and checks:

- the readings stored before the resume are untouched (same ids, entries,
  times);
- the readings committed after it are exactly the plan's entries minus
  those, once each, with new ids, and so are the listener's ``reading``
  events (none with a ``reading_id`` of None: a skipped duplicate);
- progress ``done`` never passes ``planned`` at any poll, and ends equal to it;
- the run ends ``completed`` with exactly one reading per plan entry.

The ways a run stops: the service shutting down (the run is left
``interrupted``), its simulator stopped under it (the run fails; a new
simulator on the same port takes over), and ``kill -9`` of a ``gonio
acquire`` process (resumed by ``gonio acquire --run ID``).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from gonio.acquisition.engine import RunEngine
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import write_merl
from gonio.self_command import gonio_command
from gonio.sim.launch import simulator, start_simulator, stop_simulator

from run_support import TIMEOUT, kill_when_stored, wait_for

MATERIAL = "glossy-plastic"
#: Entries of a plan: long enough that a run is still measuring when it is stopped part-way.
ENTRIES = 1500
#: Readings a run has stored when it is stopped.
STOP_AT = 200


@pytest.fixture(scope="module")
def table_path(tmp_path_factory):
    """The built-in glossy plastic as a MERL table (a simulator loads it faster than it builds it)."""
    path = tmp_path_factory.mktemp("material") / f"{MATERIAL}.binary"
    write_merl(path, builtin_table(MATERIAL))
    return str(path)


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


@pytest.fixture(scope="module")
def plan(rig):
    """The first :data:`ENTRIES` entries of a 0.5 % plan, as the plan file's dict."""
    plan = make_plan(0.005, seed=1, rig=rig).to_dict()
    plan["entries"] = plan["entries"][:ENTRIES]
    return plan


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stored(store, run_id):
    """``{reading id: (entry, time)}`` of the run's stored readings."""
    return {r["id"]: (r["entry"], r["time"]) for r in store.readings(run_id, limit=100_000)}


class Watch:
    """The ``reading`` events of one run and its progress, sampled every few ms while it runs."""

    def __init__(self, engine, run_id):
        self.engine, self.run_id = engine, run_id
        self.events, self.polls = [], []
        self.stopping = threading.Event()
        engine.add_listener(self._heard)
        self.thread = threading.Thread(target=self._poll, daemon=True)

    def _heard(self, event):
        if event["kind"] == "reading" and event["run_id"] == self.run_id:
            self.events.append(event)

    def _poll(self):
        while not self.stopping.is_set():
            self.polls.append(self.engine.progress(self.run_id))
            time.sleep(0.002)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stopping.set()
        self.thread.join()
        self.polls.append(self.engine.progress(self.run_id))


def check_resumed(store, run_id, plan, before, watch=None):
    """The checks of the module's docstring, after the resumed run ended; ``before``: :func:`stored` then."""
    planned = {e["entry"] for e in plan["entries"]}
    n = len(planned)
    assert 0 < len(before) < n, "the run was not stopped part-way"
    run = store.get_run(run_id)
    assert run["state"] == "completed", run
    after = stored(store, run_id)
    # what was stored before is untouched
    assert {i: after[i] for i in before} == before
    # what was stored after the resume: exactly the unmeasured entries, once each
    new = {i: v for i, v in after.items() if i not in before}
    assert min(new) > max(before)
    new_entries = [entry for entry, _ in new.values()]
    missing = planned - {entry for entry, _ in before.values()}
    assert len(new_entries) == len(set(new_entries)) == len(missing)
    assert set(new_entries) == missing
    assert min(t for _, t in new.values()) >= max(t for _, t in before.values())
    # one reading per entry, and the counts say so
    assert len(after) == run["readings"] == run["planned"] == n
    assert store.reading_count(run_id) == n and store.measured_entries(run_id) == planned
    if watch is None:
        return
    # what the engine measured and told its listeners after the resume: the same entries, each once
    heard = [e["entry"] for e in watch.events]
    assert len(heard) == len(set(heard)) == len(missing), f"{len(heard)} readings measured for {len(missing)}"
    assert set(heard) == missing
    assert all(e["reading_id"] in new for e in watch.events), "a reading was measured again and not stored"
    assert [e["done"] for e in watch.events] == list(range(len(before) + 1, n + 1))
    # progress never passes the plan, and ends at it
    assert len(watch.polls) > 10
    over = [p for p in watch.polls if p["done"] > p["planned"]]
    assert not over, f"progress passed the plan: {over[0]['done']} of {over[0]['planned']}"
    assert all(p["planned"] == n for p in watch.polls)
    assert watch.polls[-1]["done"] == n


def test_resume_after_shutdown_measures_exactly_the_unmeasured_entries(tmp_path, table_path, plan, rig):
    with simulator(table_path, "--speed", "0") as (_, url), Store(tmp_path / "runs.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan), url)
        engine = RunEngine(store, rig=rig)
        engine.start(run_id)
        wait_for(lambda: store.reading_count(run_id) >= STOP_AT)
        engine.shutdown(timeout=TIMEOUT)
        assert store.get_run(run_id)["state"] == "interrupted"
        before = stored(store, run_id)

        engine = RunEngine(store, rig=rig)
        with Watch(engine, run_id) as watch:
            engine.start(run_id)
            assert engine.wait(run_id, TIMEOUT) == "completed"
        check_resumed(store, run_id, plan, before, watch)


def test_resume_after_the_simulator_stopped_measures_exactly_the_unmeasured_entries(tmp_path, table_path, plan,
                                                                                     rig):
    listen = ("--listen", f"socket://127.0.0.1:{free_port()}")
    proc, url = start_simulator(table_path, "--speed", "0", *listen)
    try:
        with Store(tmp_path / "runs.sqlite") as store:
            run_id = store.create_run(store.add_plan(plan), url)
            engine = RunEngine(store, rig=rig)
            engine.start(run_id)
            wait_for(lambda: store.reading_count(run_id) >= STOP_AT)
            stop_simulator(proc)
            assert engine.wait(run_id, TIMEOUT) == "failed"
            before = stored(store, run_id)
            assert store.get_run(run_id)["readings"] == len(before)

            proc, again = start_simulator(table_path, "--speed", "0", *listen)  # the rig back on its port
            assert again == url
            with Watch(engine, run_id) as watch:
                engine.start(run_id)
                assert engine.wait(run_id, TIMEOUT) == "completed"
            check_resumed(store, run_id, plan, before, watch)
    finally:
        stop_simulator(proc)


def test_resume_after_kill_9_of_gonio_acquire_measures_exactly_the_unmeasured_entries(tmp_path, table_path,
                                                                                       plan):
    path = tmp_path / "crash.sqlite"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    with simulator(table_path, "--speed", "0") as (_, url):
        with Store(path) as store:
            run_id = store.create_run(store.add_plan(plan), url)
        command = gonio_command("acquire", "--device", url, "--db", path, "--run", run_id, "--every", 100_000)
        kill_when_stored(command, path, run_id, STOP_AT, env=env)
        with Store(path) as store:
            assert store.get_run(run_id)["state"] == "running"  # nobody marked it: its process died
            before = stored(store, run_id)

        result = subprocess.run(command + ["--json"], env=env, capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr
        record = json.loads(result.stdout)
        assert record["state"] == "completed"
        assert record["readings"] == record["planned"] == ENTRIES, record
    with Store(path) as store:
        check_resumed(store, run_id, plan, before)
        states = [e["data"]["state"] for e in store.events(run_id) if e["kind"] == "state"]
        assert states == ["created", "running", "interrupted", "running", "completed"]
