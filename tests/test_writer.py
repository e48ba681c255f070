"""The batched reading writer against a real store: committed before told, errors kept, thread ended."""

from __future__ import annotations

import threading

import pytest

from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import InvalidInput, Store
from gonio.acquisition.writer import ReadingWriter, reading_args
from gonio.devices.base import Flag, Reading

from run_support import running_run

ENTRIES = 40


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path / "runs.sqlite") as s:
        yield s


@pytest.fixture(scope="module")
def plan():
    """A 0.2 % plan cut to its first :data:`ENTRIES` entries, as the plan file's dict."""
    plan = make_plan(0.002, seed=0).to_dict()
    plan["entries"] = plan["entries"][:ENTRIES]
    return plan


def args_of(entry, n=0):
    reading = Reading(counts=(100.0 + n, 200.0, 300.0), dark=10.0, full_well=65535.0, exposure_ms=50.0, gain=1,
                      flags=Flag(0), time=1.7e9 + n)
    return reading_args(entry["entry"], int(entry["cell"]), list(entry["pose_deg"]), reading)


def test_every_reading_is_committed_before_it_is_told_in_order(store, plan):
    run_id = running_run(store, plan)
    heard = []

    def committed(entry, cell, reading_id, rho):
        # told in the writer's thread, once the reading is in the store (another connection sees it)
        with Store(store.path) as other:
            assert entry in other.measured_entries(run_id)
        heard.append((entry, cell, reading_id, rho, threading.current_thread().name))

    writer = ReadingWriter(store, run_id, committed)
    for n, entry in enumerate(plan["entries"]):
        writer.put(args_of(entry, n), [0.1, 0.2, float(n)])
    writer.drain()
    assert [h[0] for h in heard] == [e["entry"] for e in plan["entries"]]
    assert all(h[2] is not None and h[4] == f"gonio-run-{run_id}-writer" for h in heard)
    stored = store.readings(run_id)
    assert [r["entry"] for r in stored] == [e["entry"] for e in plan["entries"]]
    assert stored[3]["reflectance"] == [0.1, 0.2, 3.0] and stored[3]["counts"] == [103.0, 200.0, 300.0]
    writer.close()
    assert not writer.thread.is_alive()


def test_a_stored_entry_counts_as_done_and_an_error_stops_the_writing(store, plan):
    run_id = running_run(store, plan)
    first, second, third = plan["entries"][:3]
    store.add_readings(run_id, [(*args_of(first), None)])  # stored by a writer of a process that died
    heard = []
    writer = ReadingWriter(store, run_id, lambda entry, cell, reading_id, rho: heard.append((entry, reading_id)))
    writer.put(args_of(first), None)
    writer.drain()
    assert heard == [(first["entry"], None)]
    bad = list(args_of(second))
    bad[1] = int(third["cell"])  # not the entry's cell: the store refuses the batch
    writer.put(tuple(bad), None)
    with pytest.raises(InvalidInput, match="not cell"):
        writer.drain()
    with pytest.raises(InvalidInput, match="not cell"):
        writer.put(args_of(third), None)  # after an error nothing more is taken
    writer.close()
    assert not writer.thread.is_alive()
    assert store.measured_entries(run_id) == {first["entry"]} and len(heard) == 1
