"""brdf_fly: the rig as a Bluesky flyer, chunks of readings as EventPages into gonio's store (issue 15 (c)).

On the simulator process over its socket, a real ``RunEngine`` running
``brdf_fly`` on ``connect_rig(url).flyer`` must store exactly what ``gonio
acquire`` stores for the same plan (and score the same table), emit the
readings as event pages (one per chunk) with a reference stream, honour
the RunEngine's pause and resume (deferred: at a chunk's checkpoint;
immediate: the chunk in progress measured again, nothing emitted twice),
go on after ``RE.stop()`` with ``skip`` and after a kill -9 of the process
flying it (in a new process, each reading once), fail with the rig's error
on a stall, and refuse bad arguments before the RunEngine runs.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

pytest.importorskip("bluesky")  # the test command installs gonio[bluesky]; CI never skips (conftest)

from bluesky import RunEngine
from bluesky.run_engine import call_in_bluesky_event_loop
from bluesky.utils import FailedStatus, RunEngineInterrupted
from bluesky_support import MATERIAL, Documents
from ophyd_async.core import StoppedError

from gonio.acquisition.planner import make_plan
from gonio.acquisition.session import AcquireSession
from gonio.acquisition.states import RunState
from gonio.acquisition.store import Store
from gonio.bluesky.callback import GonioCallback
from gonio.bluesky.errors import RigFaultError
from gonio.bluesky.plans import PRIMARY, REFERENCE, ScanError, brdf_fly
from gonio.bluesky.rig_devices import connect_rig
from gonio.sim.launch import simulator

from run_support import kill_when_stored, wait_for

#: The fixtures plan, small_plan, sim, RE and rig (one simulator process and its connected devices per module).
pytest_plugins = ("bluesky_support",)


def _arrays(store, run_id):
    arrays = store.reading_arrays(run_id)
    order = np.argsort(arrays["entries"])
    return {key: value[order] for key, value in arrays.items()}


def test_same_readings_and_table_as_gonio_acquire_in_pages(tmp_path, plan, RE, sim, request):
    acquired = AcquireSession(Store(tmp_path / "acquire.sqlite"), sim, plan, every=10**6, reference=MATERIAL)
    ours = acquired.run()
    assert ours.completed and ours.readings == len(plan)
    rig = request.getfixturevalue("rig")

    documents = Documents()
    callback = GonioCallback(tmp_path / "fly.sqlite", every=10**6, reference=MATERIAL)
    RE(brdf_fly(plan, rig.flyer, lamp=rig.lamp, chunk=50, md={"sample": "glossy tile"}), [callback, documents])
    result = callback.wait(timeout=120)
    assert result.state == RunState.COMPLETED and result.readings == result.planned == len(plan)

    start = documents.docs[0][1]
    assert start["plan_name"] == "brdf_fly" and start["sample"] == "glossy tile"
    assert start["plan_args"]["chunk"] == 50
    keys = start["gonio"]["keys"]
    pages = documents.pages(PRIMARY)
    assert [len(p["time"]) for p in pages] == [50, 50, 50, len(plan) - 150]  # one page per chunk
    entries = documents.page_values(PRIMARY, keys["point"]["entry"])
    assert entries == [int(e["entry"]) for e in plan.entries]  # in plan order
    assert len(documents.pages(REFERENCE)) == 1 and callback.references == 1
    lamp_off = keys["reference"]["lamp_off"]  # the dark check, as gonio acquire takes it
    dark = documents.pages(REFERENCE)[0]["data"][keys["reference"]["dark"]][0]
    assert [documents.pages(REFERENCE)[0]["data"][k][0] for k in lamp_off] == pytest.approx([dark] * 3, abs=1.0)
    first_calibration = next(e for e in callback.store.events(result.run) if e["kind"] == "calibration")
    assert first_calibration["data"]["dark_residual"] == pytest.approx([0.0] * 3, abs=1.0)
    first = pages[0]
    assert first["data"][keys["axes"]["light_elevation"]][0] == pytest.approx(plan.entries[0]["pose_deg"][1])
    assert documents.docs[-1][1]["exit_status"] == "success" and callback.duplicates == 0

    a, b = _arrays(acquired.store, ours.run), _arrays(callback.store, result.run)
    for key in ("entries", "cells", "gain", "flags"):
        assert np.array_equal(a[key], b[key]), key
    for key in ("counts", "dark", "full_well", "exposure_ms", "pose_deg", "reflectance", "sigma"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-12, err_msg=key)
    for metric in ("render_psnr", "paper_psnr"):
        assert abs(result.metrics[metric] - ours.metrics[metric]) <= 0.01, metric
    # the step devices sharing the link see where the flyer left the arms
    readback = call_in_bluesky_event_loop(rig.axes.sensor_azimuth.readback.get_value())
    assert readback == pytest.approx(plan.entries[-1]["pose_deg"][2])
    callback.close()


def test_references_every_ends_chunks_and_each_chunk_after_it_takes_one(tmp_path, small_plan, RE, rig):
    documents = Documents()
    callback = GonioCallback(tmp_path / "refs.sqlite", online=False)
    RE(brdf_fly(small_plan, rig.flyer, chunk=25, references_every=40), [callback, documents])
    result = callback.wait(timeout=60)
    n = len(small_plan)
    sizes = [len(p["time"]) for p in documents.pages(PRIMARY)]
    expected = []
    for start in range(0, n, 40):
        block = min(40, n - start)
        expected += [25, block - 25] if block > 25 else [block]
    assert sizes == expected
    assert len(documents.pages(REFERENCE)) == -(-n // 40) == len(callback.store.calibrations(result.run))
    index_key = documents.docs[0][1]["gonio"]["keys"]["reference"]["index"]
    assert [p["data"][index_key][0] for p in documents.pages(REFERENCE)] == list(range(-(-n // 40)))
    assert result.completed and result.readings == n
    callback.close()


def _pause_after_pages(RE, pages, *, defer):
    """A callback asking ``RE`` (from another thread) to pause once ``pages`` primary pages were emitted."""
    primary, seen = set(), []

    def callback(name, doc):
        if name == "descriptor" and doc["name"] == PRIMARY:
            primary.add(doc["uid"])
        if name == "event_page" and doc["descriptor"] in primary:
            seen.append(doc)
            if len(seen) == pages:
                threading.Thread(target=RE.request_pause, kwargs={"defer": defer}).start()
    return callback


@pytest.mark.parametrize("defer", [True, False], ids=["deferred", "immediate"])
def test_pause_and_resume_measure_each_entry_once(tmp_path, small_plan, RE, rig, defer):
    callback = GonioCallback(tmp_path / "runs.sqlite", online=False)
    callback.watch(RE)
    documents = Documents()
    try:
        with pytest.raises(RunEngineInterrupted):
            RE(brdf_fly(small_plan, rig.flyer, chunk=20),
               [callback, documents, _pause_after_pages(RE, 1, defer=defer)])
        assert RE.state == "paused"
        run = callback.store.get_run(callback.run_id)
        assert run["state"] == RunState.PAUSED and 20 <= run["readings"] < len(small_plan)
        RE.resume()
    finally:
        RE.state_hook = None
    result = callback.wait(timeout=60)
    assert result.state == RunState.COMPLETED and result.readings == len(small_plan)
    key = documents.docs[0][1]["gonio"]["keys"]["point"]["entry"]
    emitted = documents.page_values(PRIMARY, key)
    assert sorted(emitted) == sorted(small_plan.entry_ids.tolist())  # every entry emitted once, pause or not
    assert callback.duplicates == 0
    entries = callback.store.reading_arrays(callback.run_id)["entries"]
    assert sorted(entries.tolist()) == sorted(small_plan.entry_ids.tolist())
    callback.close()


def test_stopped_fly_scan_goes_on_with_skip(tmp_path, small_plan, RE, rig):
    db = tmp_path / "runs.sqlite"
    first = GonioCallback(db, online=False)
    with pytest.raises(RunEngineInterrupted):
        RE(brdf_fly(small_plan, rig.flyer, chunk=30), [first, _pause_after_pages(RE, 1, defer=True)])
    RE.stop()
    stopped = first.wait(timeout=30)
    assert stopped.state == RunState.INTERRUPTED
    done = first.measured_entries()
    assert 30 <= len(done) < len(small_plan)
    first.close()

    second = GonioCallback(db, run_id=stopped.run, online=False)
    documents = Documents()
    RE(brdf_fly(small_plan, rig.flyer, chunk=30, skip=second.measured_entries()), [second, documents])
    result = second.wait(timeout=30)
    assert result.state == RunState.COMPLETED and result.run == stopped.run
    key = documents.docs[0][1]["gonio"]["keys"]["point"]["entry"]
    assert not set(documents.page_values(PRIMARY, key)) & done
    assert sorted(second.store.reading_arrays(result.run)["entries"].tolist()) == sorted(small_plan.entry_ids.tolist())
    second.close()


#: A process flying a plan into a store until it is killed (argv: simulator URL, plan file, store).
FLY_SCRIPT = """
import sys
from bluesky import RunEngine
from bluesky.run_engine import call_in_bluesky_event_loop
from gonio.acquisition.plan import Plan
from gonio.bluesky.callback import GonioCallback
from gonio.bluesky.plans import brdf_fly
from gonio.bluesky.rig_devices import connect_rig

url, plan, db = sys.argv[1:]
RE = RunEngine(context_managers=[])
rig = call_in_bluesky_event_loop(connect_rig(url))
RE(brdf_fly(Plan.load(plan), rig.flyer, chunk=10), GonioCallback(db, online=False))
"""


def test_a_killed_fly_scan_goes_on_in_a_new_process_each_reading_once(tmp_path, RE):
    plan = make_plan(0.0004, seed=7, exposure_ms=10.0)  # ~350 entries: a few seconds at --speed 0.02
    plan_path, db = tmp_path / "plan.json", tmp_path / "runs.sqlite"
    plan.save(plan_path)
    Store(db).close()  # the schema exists before the child writes, so the watcher can open it read-only
    with simulator(MATERIAL, "--speed", "0.02", "--no-noise") as (_, url):
        kill_when_stored([sys.executable, "-c", FLY_SCRIPT, url, plan_path, db], db, 1, 30)
        with Store(db, read_only=True) as store:
            before = {r["id"]: (r["entry"], tuple(r["counts"])) for r in store.readings(1, limit=100_000)}
        assert 30 <= len(before) < len(plan)
        devices = call_in_bluesky_event_loop(connect_rig(url))
        try:
            callback = GonioCallback(db, run_id=1, online=False)  # marks the dead process's run interrupted
            RE(brdf_fly(plan, devices.flyer, chunk=10, skip=callback.measured_entries()), callback)
            result = callback.wait(timeout=120)
        finally:
            devices.close()
    assert result.state == RunState.COMPLETED and result.readings == len(plan) and callback.duplicates == 0
    after = {r["id"]: (r["entry"], tuple(r["counts"])) for r in callback.store.readings(1, limit=100_000)}
    assert {i: after[i] for i in before} == before, "a reading stored before the kill changed"
    assert sorted(entry for entry, _ in after.values()) == sorted(plan.entry_ids.tolist())  # each once
    states = [e["data"]["state"] for e in callback.store.events(1) if e["kind"] == "state"]
    assert states[-3:] == ["interrupted", "running", "completed"]
    callback.close()


def test_an_abort_stops_the_chunk_in_progress_after_its_entry(tmp_path, small_plan):
    """On hardware (the link's I/O thread) a chunk runs while the loop is free: an immediate pause lands in it,
    and ``RE.abort()`` then ends it after the entry in progress instead of measuring the rest."""
    RE = RunEngine(context_managers=[])
    with simulator(MATERIAL, "--speed", "0.05", "--no-noise") as (_, url):
        devices = call_in_bluesky_event_loop(connect_rig(url, io="thread"))
        flyer = devices.flyer
        try:
            callback = GonioCallback(tmp_path / "abort.sqlite", online=False)

            def pause_in_the_second_chunk():
                wait_for(lambda: callback.session_readings >= 40 and flyer._task is not None
                         and not flyer._task.done())
                RE.request_pause(defer=False)

            watcher = threading.Thread(target=pause_in_the_second_chunk)
            watcher.start()
            with pytest.raises(RunEngineInterrupted):
                RE(brdf_fly(small_plan, flyer, chunk=40), callback)
            watcher.join()
            task = flyer._task
            RE.abort()
            wait_for(task.done)
            assert isinstance(task.exception(), StoppedError), task.exception()
            result = callback.wait(timeout=30)
            assert result.state == RunState.ABORTED and result.readings == 40  # the first chunk, stored once
        finally:
            devices.close()


def test_a_stall_fails_the_run_with_the_rigs_error(tmp_path, small_plan):
    RE = RunEngine(context_managers=[])
    with simulator(MATERIAL, "--speed", "0", "--no-noise", "--stall-axis", "LE") as (_, url):
        devices = call_in_bluesky_event_loop(connect_rig(url, home=True))
        try:
            callback = GonioCallback(tmp_path / "stall.sqlite", online=False)
            with pytest.raises(FailedStatus) as info:  # the RunEngine's wrapper of a failed status
                RE(brdf_fly(small_plan, devices.flyer, chunk=20), callback)
            assert isinstance(info.value.__cause__, RigFaultError) and "STALL" in str(info.value.__cause__)
            result = callback.wait(timeout=30)
            assert result.state == RunState.FAILED and "STALL" in result.reason
            callback.close()
        finally:
            devices.close()


def test_bad_arguments_are_clear_errors_before_the_runengine_runs(small_plan, rig):
    with pytest.raises(ScanError, match="flyer object has no prepare"):
        brdf_fly(small_plan, object())
    with pytest.raises(ScanError, match="chunk 0 is not a whole number >= 1"):
        brdf_fly(small_plan, rig.flyer, chunk=0)
    with pytest.raises(ScanError, match="references_every -1"):
        brdf_fly(small_plan, rig.flyer, references_every=-1)

    async def prepare_a_list():
        await rig.flyer.prepare([1, 2, 3])

    with pytest.raises(TypeError, match="prepare takes a FlyChunk"):
        call_in_bluesky_event_loop(prepare_a_list())
