"""The online reconstruction driven through a real store, without HTTP and without an engine.

Every store is a real SQLite file in ``tmp_path``; readings are the
glossy-plastic table's values at the cells of one 0.5 % plan, added through
``Store.add_readings`` as a run's writer adds them, and the worker finds
them by polling the store.  Runs are cut to a few hundred readings, so each
reconstruction is quick (previews are cut to 6 iterations); only one test
makes a final (full) table.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from gonio.acquisition import online as online_module
from gonio.acquisition.holdout import held_out
from gonio.acquisition.online import OnlineReconstruction
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.reconstruction.fast import FastSettings
from gonio.reconstruction.materials import load_material
from gonio.reconstruction.merl import read_merl
from gonio.reconstruction.reconstruct import reconstruct

from run_support import TIMEOUT, running_run, wait_for


@pytest.fixture(scope="module")
def plan():
    """A 0.5 % plan (about 4,400 entries), as the plan file's dict."""
    return make_plan(0.005, seed=1).to_dict()


@pytest.fixture(scope="module")
def truth():
    return load_material("glossy-plastic")


@pytest.fixture(autouse=True)
def quick_previews(monkeypatch):
    """Previews of 6 iterations instead of 12: the same solve, cut shorter still."""
    monkeypatch.setattr(online_module, "PREVIEW_SETTINGS", FastSettings(iterations=6))


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path / "runs.sqlite") as s:
        yield s


@pytest.fixture
def workers(store):
    """Online reconstructions to stop after the test, before its store closes (also when it failed)."""
    started = []
    yield started
    for online in started:
        online.stop(timeout=TIMEOUT)


def add_readings(store, run_id, plan, truth, start, stop, scale=None):
    """Readings of the plan's entries ``start:stop``: the table's value at each cell (times ``scale(cell)``)."""
    flat = truth.reshape(-1, 3)
    rows = []
    for entry in plan["entries"][start:stop]:
        cell = int(entry["cell"])
        rho = flat[cell] * (1.0 if scale is None else scale(cell))
        rows.append((entry["entry"], cell, list(entry["pose_deg"]), [1000.0, 1000.0, 1000.0], 10.0, 65535.0,
                     100.0, 1, 0, time.time(), [float(x) for x in rho]))
    store.add_readings(run_id, rows)


def estimates_of(store, run_id):
    return [e["data"] for e in store.events(run_id) if e["kind"] == "estimate"]


def test_reconstructs_every_k_readings_records_estimates_and_writes_the_final_table(store, plan, truth,
                                                                                   tmp_path, workers):
    before = set(threading.enumerate())
    run_id = running_run(store, plan)
    output = tmp_path / "final.binary"
    online = OnlineReconstruction(store, run_id, every=300, output=output, one_core=False,
                                  poll_interval=0.01).start()
    workers.append(online)
    add_readings(store, run_id, plan, truth, 0, 250)
    time.sleep(0.2)  # twenty polls
    assert online.version == 0 and online.current()["table"] is None, "reconstructed before 300 readings"
    add_readings(store, run_id, plan, truth, 250, 350)
    wait_for(lambda: online.version == 1)
    add_readings(store, run_id, plan, truth, 350, 550)  # 200 more: not yet
    time.sleep(0.2)
    assert online.version == 1
    add_readings(store, run_id, plan, truth, 550, 700)
    wait_for(lambda: online.version == 2)
    wait_for(lambda: len(estimates_of(store, run_id)) == 2)  # stored just after the version is out
    history = online.history
    assert [h["readings"] for h in history] == [350, 700]
    assert [h["version"] for h in history] == [1, 2]
    assert all(h["held_out"] > 0 and h["training"] + h["held_out"] + h["edge_held_out"] == h["readings"]
               for h in history)
    # the noise-aware figures: residuals at both held-out sets and a predicted render PSNR of the version
    assert all(h["interpolation"]["cells"] == h["held_out"] and h["estimated_render_psnr"] > 20 for h in history)
    assert online.current()["table"].shape == (90, 90, 180, 3) and not online.current()["final"]
    # every version is an "estimate" event with the figures of the history
    estimates = estimates_of(store, run_id)
    assert [(e["version"], e["readings"], e["held_out"]) for e in estimates] == \
        [(h["version"], h["readings"], h["held_out"]) for h in history]
    assert estimates[-1]["log_rmse"] == pytest.approx(history[-1]["log_rmse"])

    store.set_state(run_id, "completed")
    table = online.wait_final(TIMEOUT)
    assert online.done.is_set() and set(threading.enumerate()) == before  # the worker has ended
    # the final table is the cold fast reconstruction from every reading, written as MERL
    flat = truth.reshape(-1, 3)
    cells = np.array(sorted(int(e["cell"]) for e in plan["entries"][:700]))
    np.testing.assert_array_equal(table, reconstruct(cells, flat[cells], method="fast"))
    np.testing.assert_allclose(read_merl(output), table, rtol=1e-12)
    assert online.version == 3 and online.current()["final"]
    assert online.history[-1]["final_version"] == 3  # no estimate more: none came since the last
    [final] = [e["data"] for e in store.events(run_id) if e["kind"] == "reconstruction"]
    assert final["version"] == 3 and final["readings"] == 700 and final["path"] == str(output)
    status = online.status()
    assert status["final"] and status["final_path"] == str(output) and status["error"] is None
    assert status["estimated_render_psnr"] == final["estimated_render_psnr"] > 20
    # the final figure says where its error lies: each region alone errs less than the whole table does
    regions = final["estimate_regions"]  # exact readings: the measured cells err nowhere (inf, null in JSON)
    assert regions["measured"] is None and status["estimate_regions"]["measured"] == float("inf")
    assert set(regions) == {"measured", "in_reach", "out_of_reach"}
    assert regions["in_reach"] == status["estimate_regions"]["in_reach"]
    assert regions["in_reach"] > final["estimated_render_psnr"] - 0.5
    assert regions["out_of_reach"] > final["estimated_render_psnr"] - 0.5


def test_held_out_cells_are_kept_out_of_the_fit(store, plan, truth):
    run_id = running_run(store, plan)
    cells = np.array([int(e["cell"]) for e in plan["entries"][:600]])
    out = held_out(cells, 0.05, seed=7)
    # the held-out cells' readings are 100 times too bright: the fit must not have seen them
    bright = set(cells[out].tolist())
    add_readings(store, run_id, plan, truth, 0, 600, scale=lambda cell: 100.0 if cell in bright else 1.0)
    online = OnlineReconstruction(store, run_id, holdout=0.05, seed=7, record_events=False)
    record = online.update()
    assert record["held_out"] == out.sum() > 0 and record["training"] == (~out).sum() - record["edge_held_out"]
    # scored against readings it did not fit, the estimate is off by about log(100) = 4.6
    assert record["log_rmse"] > 3.0
    # the published table still carries every reading, held-out ones included
    table = online.estimate.reshape(-1, 3)
    flat = truth.reshape(-1, 3)
    np.testing.assert_allclose(table[cells[out]], 100.0 * flat[cells[out]], rtol=1e-12)
    assert store.events(run_id) and not [e for e in store.events(run_id) if e["kind"] == "estimate"]


def test_wake_reconstructs_at_once_and_stop_ends_the_thread(store, plan, truth, workers):
    before = set(threading.enumerate())
    run_id = running_run(store, plan)
    add_readings(store, run_id, plan, truth, 0, 400)
    online = OnlineReconstruction(store, run_id, every=300, poll_interval=60.0, one_core=False).start()
    workers.append(online)
    assert len(set(threading.enumerate()) - before) == 1
    time.sleep(0.2)
    assert online.version == 0, "the worker looked before its next poll, a minute away, without a wake"
    online.wake()
    wait_for(lambda: online.version == 1)
    assert online.history[0]["readings"] == 400
    t0 = time.monotonic()
    online.stop(timeout=10)
    assert time.monotonic() - t0 < 5, "stop waited for the poll interval"
    assert set(threading.enumerate()) == before
    assert online.done.is_set() and online.wait_final(0) is None


def test_an_aborted_run_ends_the_worker_without_a_final_table(store, plan, truth, workers):
    before = set(threading.enumerate())
    run_id = running_run(store, plan)
    add_readings(store, run_id, plan, truth, 0, 50)  # fewer than min_readings: nothing to reconstruct
    online = OnlineReconstruction(store, run_id, every=10, poll_interval=0.01).start()
    workers.append(online)
    store.set_state(run_id, "aborted")
    assert online.wait_final(TIMEOUT) is None
    assert set(threading.enumerate()) == before
    assert online.version == 0 and online.status()["final"] is False
    assert not [e for e in store.events(run_id) if e["kind"] in ("estimate", "reconstruction")]


@pytest.mark.parametrize("kwargs, message", [({"every": 0}, "every 0"), ({"holdout": 0.5}, "holdout 0.5"),
                                             ({"holdout": -0.1}, "holdout -0.1")])
def test_bad_settings_are_refused(store, plan, kwargs, message):
    run_id = running_run(store, plan)
    with pytest.raises(ValueError, match=message):
        OnlineReconstruction(store, run_id, **kwargs)


@pytest.mark.parametrize("end", ["failed", "interrupted"])
def test_a_failed_or_interrupted_run_ends_the_worker_and_its_connection(store, plan, truth, workers, end):
    before = set(threading.enumerate())
    run_id = running_run(store, plan)
    online = OnlineReconstruction(store, run_id, every=10, poll_interval=0.01).start()
    workers.append(online)
    wait_for(lambda: len(store._connections._connections) == 2)  # this thread's and the worker's
    assert online.renew(), "a worker still going can be kept going"
    store.set_state(run_id, end, reason="the rig went away")
    assert online.done.wait(TIMEOUT) and online.wait_final(0) is None and online.error is None
    assert set(threading.enumerate()) == before
    assert len(store._connections._connections) == 1, "the worker's SQLite connection was left open"
    assert not online.renew(), "an ended worker is not kept going: the resumed run gets a new one"


def test_a_paused_run_keeps_its_worker(store, plan, truth, workers):
    run_id = running_run(store, plan)
    store.set_state(run_id, "paused")
    online = OnlineReconstruction(store, run_id, every=10, poll_interval=0.01).start()
    workers.append(online)
    time.sleep(0.3)  # some 30 looks at the run
    assert not online.done.is_set() and online.renew()
    online.stop(timeout=10)
    assert online.done.is_set() and not online._thread.is_alive()


def test_a_worker_started_before_a_resume_waits_for_the_engine(store, plan, truth, workers):
    from gonio.acquisition.engine import RunEngine

    run_id = running_run(store, plan)  # on a port nobody listens on: every start fails at connecting
    store.set_state(run_id, "failed", reason="the rig went away")
    engine = RunEngine(store)
    online = OnlineReconstruction(store, run_id, every=10, poll_interval=0.01).attach(engine).start()
    workers.append(online)
    time.sleep(0.3)
    assert not online.done.is_set(), "the worker ended before the engine started the run it was made for"
    engine.start(run_id)  # `gonio acquire --run ID`: the worker first, then the resume
    assert engine.wait(run_id, TIMEOUT) == "failed"
    assert online.done.wait(TIMEOUT) and online.error is None
