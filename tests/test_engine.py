"""The run engine and the online reconstruction against the real simulator process.

Every simulator runs at ``--speed 0`` over a TCP socket and serves the
built-in glossy plastic, written once as a MERL table (a simulator loads it
in a fraction of the time it takes to build the material).  Every store is
a real SQLite file in ``tmp_path``.  Plans are one small 0.5 % plan cut to
a few hundred entries, so that the module stays well under a minute and a
half with the demo (``gonio demo --json``, the main job) included.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from gonio.acquisition import online as online_module
from gonio.acquisition.engine import RunEngine
from gonio.acquisition.online import OnlineReconstruction
from gonio.acquisition.planner import make_plan
from gonio.acquisition.run_errors import DeviceBusy, InvalidTransition
from gonio.acquisition.states import ALLOWED_ACTIONS
from gonio.acquisition.store import InvalidInput, Store
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.fast import FastSettings
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import write_merl
from gonio.sim.launch import start_simulator, stop_simulator

from run_support import TIMEOUT, wait_for

MATERIAL = "glossy-plastic"
NOWHERE = "socket://127.0.0.1:1"  # nothing listens on port 1: a run fails at connecting
#: name -> extra ``gonio sim`` arguments
SIMULATORS = {
    "main": (),
    "exact": ("--no-noise",),
    "stalling": ("--stall-axis", "LA", "--stall-after", "5"),
    "flaky": ("--corrupt-rate", "0.0005"),  # per byte: a few per cent of the replies garbled
}


@pytest.fixture(scope="module")
def truth():
    return builtin_table(MATERIAL)


@pytest.fixture(scope="module")
def sims(tmp_path_factory, truth):
    """The simulators of :data:`SIMULATORS`, started in parallel: name -> socket URL."""
    path = tmp_path_factory.mktemp("material") / f"{MATERIAL}.binary"
    write_merl(path, truth)

    def start(item):
        name, extra = item
        return name, start_simulator(str(path), "--speed", "0", *extra)

    with ThreadPoolExecutor(len(SIMULATORS)) as pool:
        started = dict(pool.map(start, SIMULATORS.items()))
    try:
        yield {name: url for name, (_, url) in started.items()}
    finally:
        for proc, _ in started.values():
            try:
                stop_simulator(proc)
            except Exception:  # keep stopping the others
                proc.kill()


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


@pytest.fixture(scope="module", autouse=True)
def planning(rig):
    """The plan of :func:`base_plan`, made in a thread while the simulators start."""
    with ThreadPoolExecutor(1) as pool:
        yield pool.submit(lambda: make_plan(0.005, seed=1, rig=rig).to_dict())


@pytest.fixture(scope="module")
def base_plan(planning):
    """A 0.5 % plan (about 4,400 entries in tour order), as the plan file's dict."""
    return planning.result()


def cut(plan, n, shuffle=None):
    """The plan with its first ``n`` entries (in a random order with ``shuffle`` as the seed)."""
    plan = dict(plan)
    entries = list(plan["entries"])
    if shuffle is not None:
        random.Random(shuffle).shuffle(entries)
    plan["entries"] = entries[:n]
    return plan


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path / "runs.sqlite") as s:
        yield s


def new_run(store, plan, url, **kwargs):
    return store.create_run(store.add_plan(plan), url, **kwargs)


def at_reading(engine, run_id, n, action):
    """Call ``action()`` from the engine's listener once ``n`` readings of ``run_id`` are committed."""
    def listener(event):
        if event["kind"] == "reading" and event["run_id"] == run_id and event["done"] == n:
            action()
    engine.add_listener(listener)


def check_readings(store, run_id, plan):
    """The run's readings are exactly the plan's entries, once each, at the planned cells."""
    readings = store.readings(run_id, limit=100_000)
    entries = [r["entry"] for r in readings]
    assert len(entries) == len(set(entries)), "an entry was stored twice"
    planned = {e["entry"]: e["cell"] for e in plan["entries"]}
    assert set(entries) == set(planned)
    assert all(r["cell"] == planned[r["entry"]] for r in readings)
    return readings


# --------------------------------------------------------------------------- a run


def test_run_completes_with_every_entry_once_and_exact_reflectance(store, sims, base_plan, truth, rig):
    plan = cut(base_plan, 400)
    run_id = new_run(store, plan, sims["exact"])
    engine = RunEngine(store, rig=rig)
    heard = []
    engine.add_listener(lambda e: heard.append(e) if e["kind"] == "reading" else None)
    engine.start(run_id)
    assert engine.wait(run_id, TIMEOUT) == "completed"
    run = store.get_run(run_id)
    assert run["state"] == "completed" and run["readings"] == run["planned"] == 400
    readings = check_readings(store, run_id, plan)
    # every listener call came after its reading was committed, in order, one per reading
    assert [e["done"] for e in heard] == list(range(1, 401))
    # a noise-free rig: the calibrated reflectance is the table's value, saturated peaks included
    rho = np.array([r["reflectance"] for r in readings])
    cells = np.array([r["cell"] for r in readings])
    np.testing.assert_allclose(rho, truth.reshape(-1, 3)[cells], rtol=1e-6, atol=1e-12)
    progress = engine.progress(run_id)
    assert progress["done"] == progress["planned"] == 400 and progress["eta_s"] == 0
    assert progress["readings_per_s"] > 50
    kinds = [e["kind"] for e in store.events(run_id)]
    states = [e["data"]["state"] for e in store.events(run_id) if e["kind"] == "state"]
    assert states == ["created", "running", "completed"]
    assert "calibration" in kinds and "connected" in kinds
    assert store.latest_calibration(run_id) is not None


# --------------------------------------------------------------------------- transitions


def test_created_run_refuses_pause_and_resume_and_aborts(store, sims, base_plan, rig):
    run_id = new_run(store, cut(base_plan, 50), sims["main"])
    engine = RunEngine(store, rig=rig)
    for action in (engine.pause, engine.resume):
        with pytest.raises(InvalidTransition, match=f"run {run_id} is created: cannot .* allows start, abort"):
            action(run_id)
    engine.abort(run_id)
    assert store.get_run(run_id)["state"] == "aborted"
    for action in (engine.start, engine.resume, engine.pause, engine.abort):
        with pytest.raises(InvalidTransition, match="is aborted: .* allows nothing"):
            action(run_id)


#: Entries of the plans that are paused or aborted mid-run.  The request is
#: made when a reading is committed, which under load can lag the
#: measuring by a few hundred readings, so the plan must be long enough not
#: to be finished by then.
LONG_PLAN = 1500


def test_pause_resume_from_running_and_paused(store, sims, base_plan, rig):
    plan = cut(base_plan, LONG_PLAN)
    run_id = new_run(store, plan, sims["main"])
    engine = RunEngine(store, rig=rig)
    at_reading(engine, run_id, 40, lambda: engine.pause(run_id, wait=False))
    engine.start(run_id)
    wait_for(lambda: engine.state(run_id) == "paused")
    assert store.get_run(run_id)["state"] == "paused"
    done = store.reading_count(run_id)
    assert 40 <= done < LONG_PLAN
    time.sleep(0.2)
    assert store.reading_count(run_id) == done, "a paused run went on measuring"
    with pytest.raises(InvalidTransition, match="is paused: cannot pause it; a paused run allows start, resume, abort"):
        engine.pause(run_id)
    engine.resume(run_id)
    # resume returns once the run is running again, not merely asked to
    assert store.get_run(run_id)["state"] != "paused" and engine.progress(run_id)["state"] != "paused"
    assert engine.wait(run_id, TIMEOUT) == "completed"
    check_readings(store, run_id, plan)
    states = [e["data"]["state"] for e in store.events(run_id) if e["kind"] == "state"]
    assert states == ["created", "running", "paused", "running", "completed"]
    for action in (engine.start, engine.resume, engine.pause, engine.abort):
        with pytest.raises(InvalidTransition, match=f"run {run_id} is completed: cannot .* allows nothing"):
            action(run_id)


def test_abort_from_running_and_from_paused(store, sims, base_plan, rig):
    engine = RunEngine(store, rig=rig)
    plan = cut(base_plan, LONG_PLAN)
    running = new_run(store, plan, sims["main"])
    at_reading(engine, running, 30, lambda: engine.abort(running, reason="enough", wait=False))
    engine.start(running)
    assert engine.wait(running, TIMEOUT) == "aborted"
    run = store.get_run(running)
    assert run["reason"] == "enough" and 30 <= run["readings"] < LONG_PLAN
    with pytest.raises(InvalidTransition, match="is aborted"):
        engine.start(running)

    paused = new_run(store, plan, sims["main"])
    at_reading(engine, paused, 30, lambda: engine.pause(paused, wait=False))
    engine.start(paused)
    wait_for(lambda: engine.state(paused) == "paused")
    engine.abort(paused)
    assert engine.wait(paused, TIMEOUT) == "aborted"
    states = [e["data"]["state"] for e in store.events(paused) if e["kind"] == "state"]
    assert states == ["created", "running", "paused", "aborted"]
    assert ALLOWED_ACTIONS["aborted"] == ()


def test_second_run_on_a_busy_device_is_refused(store, sims, base_plan, rig):
    engine = RunEngine(store, rig=rig)
    plan = cut(base_plan, LONG_PLAN)  # paused mid-run: long enough not to be finished by then
    first = new_run(store, plan, sims["main"])
    second = new_run(store, cut(base_plan, 50), sims["main"])
    at_reading(engine, first, 10, lambda: engine.pause(first, wait=False))
    engine.start(first)
    wait_for(lambda: engine.state(first) == "paused")
    with pytest.raises(DeviceBusy, match=f"busy with run {first}"):
        engine.start(second)
    with pytest.raises(DeviceBusy):  # another engine of the same process too
        RunEngine(store, rig=rig).start(second)
    assert store.get_run(second)["state"] == "created"
    engine.abort(first)
    engine.start(second)
    assert engine.wait(second, TIMEOUT) == "completed"


def test_shutdown_leaves_running_and_paused_runs_interrupted_and_resumable(store, sims, base_plan, rig):
    engine = RunEngine(store, rig=rig)
    plan = cut(base_plan, LONG_PLAN)
    running = new_run(store, plan, sims["main"])
    paused = new_run(store, plan, sims["exact"])
    at_reading(engine, paused, 20, lambda: engine.pause(paused, wait=False))
    engine.start(paused)
    wait_for(lambda: engine.state(paused) == "paused")
    engine.start(running)
    wait_for(lambda: store.reading_count(running) >= 30)
    engine.shutdown(timeout=TIMEOUT)
    assert engine.active_runs() == []
    for run_id, before in ((running, "running"), (paused, "paused")):
        run = store.get_run(run_id)
        assert run["state"] == "interrupted" and run["reason"] == "the service shut down", run
        states = [e["data"]["state"] for e in store.events(run_id) if e["kind"] == "state"]
        assert states[-2:] == [before, "interrupted"]
    assert store.reading_count(running) < LONG_PLAN
    engine.start(running)  # interrupted is resumable: it goes on at its first unmeasured entry
    assert engine.wait(running, TIMEOUT) == "completed"
    check_readings(store, running, plan)


# --------------------------------------------------------------------------- faults and crashes


def test_device_fault_fails_the_run_with_the_reason(store, sims, base_plan, rig):
    plan = cut(base_plan, 100)
    run_id = new_run(store, plan, sims["stalling"])
    engine = RunEngine(store, rig=rig)
    online = OnlineReconstruction(store, run_id, every=10_000, poll_interval=0.05).attach(engine).start()
    engine.start(run_id)
    assert engine.wait(run_id, TIMEOUT) == "failed"
    run = store.get_run(run_id)
    assert "DeviceFault" in run["reason"] and "STALL" in run["reason"]
    # the run's online reconstruction ends with it, and lets go of the engine's events
    assert online.done.wait(TIMEOUT) and online.error is None and online.final_table is None
    assert not online._thread.is_alive() and online._on_event not in engine._recorder._listeners
    assert not online.renew(), "an ended worker cannot be kept going: a resumed run needs a new one"
    faults = [e["data"] for e in store.events(run_id) if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["error"] == "DeviceFault" and faults[0]["transcript"]
    # the readings taken before the stall are kept, once each
    readings = store.readings(run_id)
    assert 1 <= len(readings) < 100
    assert len({r["entry"] for r in readings}) == len(readings)
    with pytest.raises(InvalidTransition, match="is failed: cannot pause it; a failed run allows start, resume, abort"):
        engine.pause(run_id)
    assert engine.progress(run_id)["state"] == "failed"
    # the cause is gone (the stall was injected once; homing clears it): start goes on where it stopped
    online = OnlineReconstruction(store, run_id, every=10_000, final_estimate=False).attach(engine)
    engine.start(run_id)
    online.start()
    assert engine.wait(run_id, TIMEOUT) == "completed"
    check_readings(store, run_id, plan)
    assert store.get_run(run_id)["reason"] is None, "the completed run kept the failure's reason"
    assert online.wait_final(TIMEOUT) is not None and not online._thread.is_alive()


@pytest.mark.parametrize("options", [{"reference_every": "often"}, {"saturation_retries": [8]}])
def test_a_bad_run_option_fails_the_run_and_lets_go_of_the_device(store, base_plan, rig, options):
    plan = cut(base_plan, 10)
    (name, value), = options.items()
    with pytest.raises(InvalidInput, match=re.escape(f"run option {name} {value!r} is not a number")):
        new_run(store, plan, NOWHERE, options=options)  # refused when the run is created
    # a run stored before the check (or edited by hand) fails when it starts, with the reason
    run_id = new_run(store, plan, NOWHERE)
    store._conn().execute("UPDATE runs SET options = ? WHERE id = ?", (json.dumps(options), run_id))
    engine = RunEngine(store, rig=rig)
    engine.start(run_id)
    assert engine.wait(run_id, 10) == "failed" and not engine.is_active(run_id)
    run = store.get_run(run_id)
    assert run["reason"].startswith(f"bad run options: run option {name} {value!r} is not a number; accepted: "), run
    faults = [e["data"] for e in store.events(run_id) if e["kind"] == "fault"]
    assert faults == [{"error": "RunOptionError", "message": run["reason"][len("bad run options: "):],
                       "internal": False}]
    other = new_run(store, plan, NOWHERE)
    engine.start(other)  # the device is free again (no DeviceBusy)
    assert engine.wait(other, TIMEOUT) == "failed" and "DeviceConnectionError" in store.get_run(other)["reason"]


CHILD = textwrap.dedent("""
    import sys
    from gonio.acquisition.engine import RunEngine
    from gonio.acquisition.store import Store
    store = Store(sys.argv[1])
    engine = RunEngine(store)
    engine.start(int(sys.argv[2]))
    engine.wait(int(sys.argv[2]))
""")


def test_resume_after_kill_9_loses_and_duplicates_nothing(tmp_path, sims, base_plan, rig):
    path = tmp_path / "crash.sqlite"
    plan = cut(base_plan, 2500)
    with Store(path) as store:
        run_id = new_run(store, plan, sims["main"])
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(run_id)])
    try:
        with Store(path, read_only=True) as watcher:  # the child is the writer
            wait_for(lambda: watcher.reading_count(run_id) >= 300 or child.poll() is not None)
        assert child.poll() is None, "the run ended before it could be killed"
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
    with Store(path) as store:  # the service starting again
        assert store.get_run(run_id)["state"] == "running"
        assert store.mark_interrupted() == [run_id]
        run = store.get_run(run_id)
        assert run["state"] == "interrupted" and 300 <= run["readings"] < 2500
        engine = RunEngine(store, rig=rig)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        check_readings(store, run_id, plan)
        assert store.get_run(run_id)["readings"] == 2500
        states = [e["data"]["state"] for e in store.events(run_id) if e["kind"] == "state"]
        assert states == ["created", "running", "interrupted", "running", "completed"]


# --------------------------------------------------------------------------- online reconstruction of a run
# (the online reconstruction on its own: tests/test_online.py)


def test_online_estimate_and_held_out_error_fall_with_readings(store, sims, base_plan, rig, truth, tmp_path,
                                                              monkeypatch):
    monkeypatch.setattr(online_module, "PREVIEW_SETTINGS", FastSettings(iterations=6))  # quicker previews
    plan = cut(base_plan, 3600, shuffle=0)  # a random order: every prefix is a uniform draw
    run_id = new_run(store, plan, sims["main"])
    engine = RunEngine(store, rig=rig)
    output = tmp_path / "online.binary"
    online = OnlineReconstruction(store, run_id, every=1200, output=output, reference=truth,
                                  one_core=False).attach(engine).start()
    # The simulator measures faster than a reconstruction runs (the engine never waits for it): pause
    # every 1,200 readings until the estimate is out, to have several.
    pause_at = {"n": 1200, "asked": None}

    def pauser(event):
        if event["kind"] == "reading" and pause_at["n"] is not None and event["done"] >= pause_at["n"]:
            pause_at["asked"], pause_at["n"] = pause_at["n"], None
            engine.pause(run_id, wait=False)

    engine.add_listener(pauser)
    engine.start(run_id)
    pauses = 0
    while engine.wait(run_id, 0.01) != "completed":
        # Act once per pause the listener asked for (pause_at["n"] is None until we resume): the
        # state may still read "paused" for a moment after resume().
        if pause_at["n"] is not None or engine.state(run_id) != "paused":
            continue
        wait_for(lambda: online.history and online.history[-1]["readings"] >= pause_at["asked"])
        assert online.current()["table"].shape == (90, 90, 180, 3)
        pause_at["n"] = online.history[-1]["readings"] + 1200
        pauses += 1
        engine.resume(run_id)
    table = online.wait_final(TIMEOUT)
    history = online.history
    counts = [h["readings"] for h in history]
    assert len(counts) == pauses + 1 >= 3 and counts[0] >= 1200 and counts[-1] == 3600, counts
    errors = [h["log_rmse"] for h in history]
    print(f"\nheld-out log RMS at {counts} readings: {[round(e, 4) for e in errors]}; held-out PSNR "
          f"{[round(h['psnr'], 2) for h in history]} dB; final render PSNR {online.metrics['render_psnr']:.2f} dB "
          f"(preview seconds {[round(h['seconds'], 2) for h in history]}, final {online.final_seconds:.2f})")
    # a few dozen held-out cells per version: the error falls over the run, not always from one version to the next
    assert errors[-1] < errors[0], f"held-out error did not fall: {errors}"
    assert history[-1]["psnr"] > history[0]["psnr"]
    assert all(h["held_out"] > 0 and h["training"] + h["held_out"] <= h["readings"] for h in history)
    assert table.shape == (90, 90, 180, 3) and np.isfinite(table).all()
    assert online.current()["final"] and online.version == len(history) + 1
    # 2 dB under the lowest final Metric 1 of this run: 37.94, 37.87, 37.92 dB on simulator seeds 0, 1, 2
    # without the pauses, 37.85 dB with them (a pause recalibrates: other noise); no bench has the case
    assert output.is_file() and online.metrics["render_psnr"] > 35.8
    kinds = [e["kind"] for e in store.events(run_id)]
    assert kinds.count("estimate") == len(history) and kinds.count("reconstruction") == 1


# --------------------------------------------------------------------------- the demo


def test_demo_json_on_glossy_plastic(tmp_path):
    out = tmp_path / "demo"
    t0 = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "gonio", "demo", "--json", "--out", str(out)],
                            capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - t0
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    print(f"\ngonio demo: render PSNR {record['render_psnr']:.2f} dB, paper PSNR {record['paper_psnr']:.2f} dB, "
          f"log RMSE {record['log_rmse']:.4f}, {record['readings']} readings, {record['seconds']:.1f} s "
          f"({record['readings_per_s']:.0f} readings/s; wall {seconds:.1f} s)")
    # 2 dB under the lowest Metric 1 of the demo with --seed 0, 1, 2 (40.51, 40.29, 40.36 dB; seed 0, this
    # case, is also benchmarks/results/service.json's final table, 40.51 dB)
    assert record["render_psnr"] > 38.2
    assert record["readings"] == record["planned"] > 40_000
    for key in ("paper_psnr", "log_rmse", "seconds", "estimated_render_psnr"):
        assert isinstance(record[key], float)
    # the online estimate of the final table, made without the truth, predicts its Metric 1
    # the estimate is 0.45-8.69 dB off over the nine rows of gonio bench sim-quality (its target, 2 dB, is
    # not met yet); this guards against a gross break of it, the bench holds the target
    assert abs(record["estimated_render_psnr"] - record["render_psnr"]) < 10.0
    for key in ("table", "png", "report", "db"):
        assert os.path.isfile(record[key]), key
    assert "render PSNR" in open(record["report"], encoding="utf-8").read()


def test_progress_of_a_finished_run_follows_the_store(store, base_plan, rig):
    # A failed run aborted afterwards: the engine's record of the run's
    # thread still says failed, the store says aborted, and progress must
    # say what the store says.  (Nothing listens on port 1: the run fails
    # at connecting.)
    run_id = new_run(store, cut(base_plan, 10), "socket://127.0.0.1:1")
    engine = RunEngine(store, rig=rig)
    engine.start(run_id)
    assert engine.wait(run_id, TIMEOUT) == "failed"
    engine.abort(run_id)
    progress = engine.progress(run_id)
    assert progress["state"] == "aborted" and progress["done"] == 0


def test_link_retries_are_recorded_and_lose_nothing(store, sims, base_plan, rig):
    plan = cut(base_plan, 200)
    run_id = new_run(store, plan, sims["flaky"])
    engine = RunEngine(store, rig=rig)
    engine.start(run_id)
    assert engine.wait(run_id, TIMEOUT) == "completed"
    check_readings(store, run_id, plan)
    link = [e["data"] for e in store.events(run_id) if e["kind"] == "link"]
    assert link, "garbled replies were retried but no link event says so"
    entries = {r["entry"] for r in store.readings(run_id, limit=1000)}
    assert all(e["entry"] in entries and e["retries"] + e["damaged"] > 0 for e in link)
