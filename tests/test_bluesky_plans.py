"""gonio plans as Bluesky plans: brdf_scan on a real RunEngine, GonioCallback into gonio's store (issue 15).

Target (a): a plan run by a real ``RunEngine`` on the ophyd-async devices of
the simulator process (``connect_rig``, over the socket) stores the same
readings as ``gonio acquire`` on the same simulator with noise off, and its
final table scores the same (to 0.01 dB).  Then the RunEngine's own pause and
resume (deferred and immediate), ``RE.stop()`` and going on with the run in a
new callback, with no reading stored twice; and bad input.  A small plan
(a few hundred entries) keeps the file fast.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

pytest.importorskip("bluesky")  # the test command installs gonio[bluesky]; CI never skips (conftest)

from bluesky.utils import RunEngineInterrupted
from bluesky_support import MATERIAL, Documents

from gonio.acquisition.plan_file import PlanError
from gonio.acquisition.session import AcquireSession
from gonio.acquisition.states import RunState
from gonio.acquisition.store import Store
from gonio.bluesky.callback import CallbackError, GonioCallback
from gonio.bluesky.plans import PRIMARY, REFERENCE, ScanError, brdf_scan

#: The fixtures plan, small_plan, sim, RE and rig (one simulator process and its connected devices per module).
pytest_plugins = ("bluesky_support",)


def _entries(store, run_id):
    arrays = store.reading_arrays(run_id)
    order = np.argsort(arrays["entries"])
    return {key: value[order] for key, value in arrays.items()}


def test_target_a_same_readings_and_table_as_gonio_acquire(tmp_path, plan, RE, sim, request):
    """(a): every planned reading in the documents and the store, the same readings and metrics as acquire.

    Both on the one simulator process: ``gonio acquire``'s run first (it puts the lamp out at its end),
    then the ophyd-async devices connect to it and the RunEngine measures the same plan.
    """
    acquired = AcquireSession(Store(tmp_path / "acquire.sqlite"), sim, plan, every=10**6, reference=MATERIAL)
    ours = acquired.run()
    assert ours.completed and ours.readings == len(plan)
    rig = request.getfixturevalue("rig")

    documents = Documents()
    callback = GonioCallback(tmp_path / "bluesky.sqlite", every=10**6, reference=MATERIAL,
                             output=tmp_path / "bluesky.binary")
    RE(brdf_scan(plan, rig.axes, rig.detector, lamp=rig.lamp, md={"sample": "glossy test tile"}),
       [callback, documents])
    result = callback.wait(timeout=120)
    assert result.state == RunState.COMPLETED and result.readings == result.planned == len(plan)

    start = documents.docs[0][1]
    assert start["sample"] == "glossy test tile" and start["gonio"]["plan"]["entries"] == plan.to_dict()["entries"]
    events = documents.events(PRIMARY)
    point = start["gonio"]["keys"]["point"]
    assert sorted(e["data"][point["entry"]] for e in events) == sorted(plan.entry_ids.tolist())
    assert len(documents.events(REFERENCE)) == len(callback.store.calibrations(result.run)) >= 1
    reference_keys = start["gonio"]["keys"]["reference"]  # the lamp-off dark check goes with the first reference
    first_reference = documents.events(REFERENCE)[0]["data"]
    assert [first_reference[k] for k in reference_keys["lamp_off"]] == pytest.approx(
        [first_reference[start["gonio"]["keys"]["detector"]["dark"]]] * 3, abs=1.0)
    calibrations = [e["data"] for e in callback.store.events(result.run) if e["kind"] == "calibration"]
    assert calibrations[0]["dark_residual"] == pytest.approx([0.0] * 3, abs=1.0)
    assert all("dark_residual" not in c for c in calibrations[1:])
    assert documents.docs[-1][1]["exit_status"] == "success" and callback.duplicates == 0

    a, b = _entries(acquired.store, ours.run), _entries(callback.store, result.run)
    for key in ("entries", "cells", "gain", "flags"):
        assert np.array_equal(a[key], b[key]), key
    for key in ("counts", "dark", "full_well", "exposure_ms", "pose_deg", "reflectance", "sigma"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-12, err_msg=key)
    for metric in ("render_psnr", "paper_psnr"):
        assert abs(result.metrics[metric] - ours.metrics[metric]) <= 0.01, metric
    assert abs(result.metrics["log_rmse"] - ours.metrics["log_rmse"]) <= 1e-4
    assert (tmp_path / "bluesky.binary").stat().st_size > 0
    assert result.estimated_render_psnr is not None and result.error_estimate["readings"] == len(plan)
    callback.close()


def _pause_after(RE, events, *, defer):
    """A callback asking ``RE`` (from another thread, as a user would) to pause after ``events`` readings."""
    seen, primary = [], set()

    def callback(name, doc):
        if name == "descriptor" and doc["name"] == PRIMARY:
            primary.add(doc["uid"])
        if name == "event" and doc["descriptor"] in primary:
            seen.append(doc)
            if len(seen) == events:
                threading.Thread(target=RE.request_pause, kwargs={"defer": defer}).start()
    return callback


@pytest.mark.parametrize("defer", [True, False], ids=["deferred", "immediate"])
def test_pause_and_resume_through_the_runengine_store_no_reading_twice(tmp_path, small_plan, RE, rig, defer):
    callback = GonioCallback(tmp_path / "runs.sqlite", online=False)
    callback.watch(RE)
    documents = Documents()
    try:
        with pytest.raises(RunEngineInterrupted):
            RE(brdf_scan(small_plan, rig.axes, rig.detector), [callback, documents, _pause_after(RE, 20, defer=defer)])
        assert RE.state == "paused"
        run = callback.store.get_run(callback.run_id)
        assert run["state"] == RunState.PAUSED
        assert 20 <= run["readings"] < len(small_plan)  # committed before the store says paused
        RE.resume()
    finally:
        RE.state_hook = None
    result = callback.wait(timeout=60)
    assert result.state == RunState.COMPLETED and result.readings == len(small_plan)
    entries = callback.store.reading_arrays(callback.run_id)["entries"]
    assert sorted(entries.tolist()) == sorted(small_plan.entry_ids.tolist())  # each once
    primary = documents.events(PRIMARY)
    assert len(primary) == len(small_plan) + callback.duplicates  # a rewound entry is seen again, stored once
    if defer:
        assert callback.duplicates == 0  # a deferred pause waits for the next entry's checkpoint
    states = [e["data"]["state"] for e in callback.store.events(callback.run_id) if e["kind"] == "state"]
    assert states[-3:] == ["paused", "running", "completed"]
    callback.close()


def test_stopped_run_goes_on_in_a_new_callback_with_skip(tmp_path, small_plan, RE, rig):
    """RE.stop() leaves the run interrupted; a callback on that run and brdf_scan(skip=...) finish it."""
    db = tmp_path / "runs.sqlite"
    first = GonioCallback(db, online=False)
    with pytest.raises(RunEngineInterrupted):
        RE(brdf_scan(small_plan, rig.axes, rig.detector), [first, _pause_after(RE, 15, defer=True)])
    RE.stop()
    stopped = first.wait(timeout=30)
    assert stopped.state == RunState.INTERRUPTED and "unmeasured" in stopped.reason
    done = first.measured_entries()
    assert 15 <= len(done) < len(small_plan)
    first.close()

    second = GonioCallback(db, run_id=stopped.run, online=False)
    documents = Documents()
    RE(brdf_scan(small_plan, rig.axes, rig.detector, skip=second.measured_entries()), [second, documents])
    result = second.wait(timeout=30)
    assert result.state == RunState.COMPLETED and result.run == stopped.run
    assert len(documents.events(PRIMARY)) == len(small_plan) - len(done)
    entries = second.store.reading_arrays(result.run)["entries"].tolist()
    assert sorted(entries) == sorted(small_plan.entry_ids.tolist())
    second.close()


def test_replayed_event_is_counted_not_stored(tmp_path, small_plan, RE, rig):
    """The same event twice (what a rewind sends) is stored once; the callback counts the duplicate."""
    documents = Documents()
    RE(brdf_scan(small_plan, rig.axes, rig.detector, references_every=0), documents)
    callback = GonioCallback(tmp_path / "replay.sqlite", online=False)
    docs = documents.docs
    first = next(i for i, (name, doc) in enumerate(docs) if name == "event" and doc in documents.events(PRIMARY))
    for name, doc in docs[:first + 1] + [docs[first]] + docs[first + 1:]:
        callback(name, doc)
    result = callback.wait(timeout=30)
    assert callback.duplicates == 1 and result.readings == len(small_plan) and result.completed
    callback.close()


def test_bad_arguments_are_clear_errors_before_the_runengine_runs(tmp_path, small_plan, rig):
    with pytest.raises(ScanError, match="3 given; give the four axes"):
        brdf_scan(small_plan, list(rig.axes)[:3], rig.detector)
    with pytest.raises(ScanError, match="no sensor_elevation"):
        brdf_scan(small_plan, {name: axis for name, axis in rig.axes.as_dict().items() if name != "sensor_elevation"},
                  rig.detector)
    with pytest.raises(ScanError, match="has no exposure_ms, mode, counts_r"):
        brdf_scan(small_plan, rig.axes, object())
    with pytest.raises(ScanError, match="references_every -1"):
        brdf_scan(small_plan, rig.axes, rig.detector, references_every=-1)
    with pytest.raises(ScanError, match="not a gonio plan"):
        brdf_scan(42, rig.axes, rig.detector)
    truncated = tmp_path / "plan.json"
    truncated.write_text(small_plan.to_json()[:500])
    with pytest.raises(PlanError, match="plan.json"):
        brdf_scan(truncated, rig.axes, rig.detector)
    with pytest.raises(CallbackError, match="every 0"):
        GonioCallback(tmp_path / "x.sqlite", every=0)


def test_callback_refuses_documents_that_are_not_a_brdf_scan(tmp_path, small_plan, plan):
    callback = GonioCallback(tmp_path / "x.sqlite", online=False)
    with pytest.raises(CallbackError, match="no md\\['gonio'\\] plan"):
        callback("start", {"uid": "abc", "time": 0.0, "plan_name": "count"})
    with pytest.raises(CallbackError, match="no brdf_scan run reached"):
        callback.wait(timeout=0)
    callback.close()
    # going on with a run of another plan
    with Store(tmp_path / "y.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan.to_dict()), "bluesky:test")
        other = GonioCallback(store, run_id=run_id, online=False)
        start = {"uid": "u1", "time": 0.0, "gonio": {"version": 1, "plan": small_plan.to_dict(), "keys": {}}}
        with pytest.raises(CallbackError, match=f"not the plan of run {run_id}"):
            other("start", start)
