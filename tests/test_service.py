"""The service without HTTP: :class:`gonio.api.service.Service` over a real store, driven from Python.

Nothing is mocked: the store is a SQLite file in ``tmp_path``, the device a
``gonio sim`` process the service launches (``--speed 0``: a 30-entry run
completes in a moment), and the run's final table comes from its online
reconstruction.  The HTTP contract itself is tested in ``test_api_*.py``.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from gonio.acquisition.engine import InvalidTransition
from gonio.acquisition.planner import make_plan
from gonio.acquisition.states import ALLOWED_ACTIONS, EventKind, RunState
from gonio.acquisition.store import NotFound, Store
from gonio.api.devices import device_id_of
from gonio.api.errors import NoEstimate, ServiceError, UnknownDevice
from gonio.api.reconstructions import MIN_EVERY, Reconstructions
from gonio.api.service import Service
from gonio.reconstruction.merl import read_merl

#: A service thread that dies of an exception fails the test.
pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")

SIMULATOR = {"material": "glossy-plastic", "noise": True, "speed": 0.0, "seed": 0}
ENTRIES = 30
TIMEOUT = 90.0


def service_threads():
    return {t for t in threading.enumerate() if t.name.startswith("gonio-")}


def wait_for(what, predicate, timeout=TIMEOUT, interval=0.05):
    """Call ``what()`` until ``predicate(value)``; the value."""
    deadline = time.monotonic() + timeout
    while True:
        value = what()
        if predicate(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out: {value}")
        time.sleep(interval)


@pytest.fixture(scope="module")
def plan_file():
    """A small plan file: the first :data:`ENTRIES` entries of a 0.2 % plan."""
    data = make_plan(0.002, seed=3).to_dict()
    return dict(data, entries=data["entries"][:ENTRIES])


@pytest.fixture
def service(tmp_path):
    before = service_threads()
    service = Service(tmp_path / "gonio.sqlite").open()
    try:
        yield service
    finally:
        service.close()
    # stopping the service ends the threads it started (engine, reconstructions, simulator launches)
    wait_for(lambda: service_threads() - before, lambda left: not left, timeout=30.0)


def test_a_run_from_start_to_final_table(service, plan_file):
    device = service.add_device(simulator=SIMULATOR)
    assert device["status"] == "ready" and device["url"].startswith("socket://127.0.0.1:")
    assert device["simulator"] == SIMULATOR and device["busy_run"] is None and device["pid"] > 0
    assert service.list_devices() == [device] and service.get_device(device["id"]) == device

    plan = service.create_plan(file=plan_file)
    assert plan["entries"] == ENTRIES and service.get_plan(plan["id"]) == plan
    assert service.list_plans() == [plan] and len(service.plan_entries(plan["id"])) == ENTRIES

    run = service.create_run(plan["id"], device["id"])
    assert run["state"] == RunState.CREATED and run["device"] == f"device:{device['id']}"
    assert run["device_id"] == device["id"] == device_id_of(run["device"])
    assert run["allowed"] == list(ALLOWED_ACTIONS[RunState.CREATED])
    assert run["progress"] == {"done": 0, "planned": ENTRIES, "fraction": 0.0, "readings_per_s": None,
                               "eta_s": None}
    assert run["estimate"] is None and run["metrics"] is None
    with pytest.raises(NoEstimate) as refused:
        service.table_file(run["id"])
    assert refused.value.status == 409 and "no reconstructed table yet" in str(refused.value)

    started = service.start_run(run["id"])
    assert started["state"] in (RunState.RUNNING, RunState.COMPLETED)
    done = wait_for(lambda: service.run_view(run["id"]), lambda r: r["state"] == RunState.COMPLETED)
    assert done["progress"]["done"] == done["progress"]["planned"] == ENTRIES
    assert done["progress"]["fraction"] == 1.0 and done["progress"]["eta_s"] == 0.0
    assert done["allowed"] == [] and done["finished"] is not None
    assert service.cached_run_view(run["id"])["state"] == RunState.COMPLETED
    assert [r["id"] for r in service.list_runs()] == [run["id"]]
    assert service.live_progress() == [] and service.live_progress(run["id"]) == []
    assert service.get_device(device["id"])["busy_run"] is None
    with pytest.raises(InvalidTransition):
        service.pause_run(run["id"])

    page = service.readings_page(run["id"], 0, 10)
    assert len(page["readings"]) == 10 and page["next"] == page["last_id"] == page["readings"][-1]["id"]
    rest = service.readings_page(run["id"], page["next"], 1000)
    assert len(rest["readings"]) == ENTRIES - 10 and rest["next"] is None
    kinds = [e["kind"] for e in service.events_page(run["id"], 0, 1000)["events"]]
    assert kinds.count(EventKind.STATE) >= 3 and EventKind.CONNECTED in kinds

    # the online reconstruction writes the final table; until then NoEstimate or an estimate version
    path, info = wait_for(lambda: _table_or_none(service, run["id"]), lambda answer: answer and answer[1]["final"])
    assert info["readings"] == ENTRIES
    assert path == service.reconstructions.table_path(run["id"]) and np.isfinite(read_merl(path)).any()
    view = wait_for(lambda: service.run_view(run["id"]), lambda r: r["estimate"]["final"])
    assert view["estimate"]["readings"] == ENTRIES and view["estimate"]["error"] is None

    export = service.export(run["id"], "csv")
    try:
        assert len(export.read_text().strip().splitlines()) == ENTRIES + 1  # a header, then one line a reading
    finally:
        export.unlink()
    with pytest.raises(ServiceError) as no_reference:
        service.comparison_file(run["id"])
    assert no_reference.value.status == 404 and "no reference table" in str(no_reference.value)


def _table_or_none(service, run_id):
    try:
        return service.table_file(run_id)
    except NoEstimate:
        return None


def test_unknown_ids_and_refused_requests(service, plan_file):
    with pytest.raises(UnknownDevice) as unknown:
        service.get_device(7)
    assert unknown.value.status == 404 and isinstance(unknown.value, ServiceError)
    assert str(unknown.value) == "no device with id 7; GET /devices lists them"
    plan = service.create_plan(file=plan_file)
    with pytest.raises(UnknownDevice):
        service.create_run(plan["id"], 7)
    assert service.list_runs() == []

    # an unknown run or plan is the store's NotFound (the app answers it with a 404 naming it)
    for call in (service.run_view, service.start_run, service.abort_run, service.table_file):
        with pytest.raises(NotFound, match="999"):
            call(999)
    with pytest.raises(NotFound, match="999"):
        service.get_plan(999)

    port = service.add_device(url="socket://127.0.0.1:9")
    assert port["kind"] == "port" and port["status"] == "registered" and port["simulator"] is None
    with pytest.raises(ServiceError) as twice:
        service.add_device(url="socket://127.0.0.1:9")
    assert twice.value.status == 409 and f"device {port['id']}" in str(twice.value)
    with pytest.raises(ServiceError) as bad_rate:
        service.create_plan(rate=2.0)
    assert bad_rate.value.status == 422


def test_a_failed_run_leaves_no_thread_and_a_resumed_one_is_reconstructed_again(service, plan_file):
    before = service_threads()
    port = service.add_device(url="socket://127.0.0.1:1")  # nothing listens: every start fails at connecting
    run = service.create_run(service.create_plan(file=plan_file)["id"], port["id"])
    for generation, action in enumerate((service.start_run, service.resume_run, service.start_run), start=1):
        action(run["id"])
        assert service.reconstructions.generation(run["id"]) == generation  # a new one for each start
        failed = wait_for(lambda: service.run_view(run["id"]), lambda r: r["state"] == RunState.FAILED)
        assert failed["reason"].startswith("DeviceConnectionError: ") and failed["finished"] is not None
        # the run's online reconstruction ended with it: no thread polls a failed run
        wait_for(service_threads, lambda now: now <= before, timeout=10.0)
        assert service.reconstructions.get(run["id"]) is None  # it had nothing to show
        assert service.run_view(run["id"])["estimate"] is None
    aborted = service.abort_run(run["id"])
    assert aborted["state"] == RunState.ABORTED and aborted["estimate"] is None
    assert service_threads() <= before


def test_closing_ends_its_threads_and_a_reopened_service_goes_on(tmp_path, plan_file):
    db = tmp_path / "gonio.sqlite"
    before = service_threads()
    first = Service(db).open()
    try:
        slow = dict(SIMULATOR, speed=0.05)  # a run stays running for many seconds
        device = first.add_device(simulator=slow)
        proc = first.devices.get(device["id"]).proc
        run = first.create_run(first.create_plan(file=plan_file)["id"], device["id"])
        assert first.start_run(run["id"])["state"] == RunState.RUNNING
        assert first.get_device(device["id"])["busy_run"] == run["id"]
        [live] = first.live_progress()
        assert live["run_id"] == run["id"] and live["state"] == RunState.RUNNING and live["planned"] == ENTRIES
        running = {t.name for t in service_threads() - before}
        assert {f"gonio-run-{run['id']}", f"gonio-online-{run['id']}"} <= running, running
    finally:
        first.close()
    wait_for(lambda: service_threads() - before, lambda left: not left, timeout=30.0)
    assert proc.poll() is not None, "close() left the simulator running"
    assert first.devices.view(first.devices.get(device["id"]), {})["status"] == "stopped"

    second = Service(db).open()
    try:
        assert second.interrupted == []  # close() left the run interrupted itself (resumable)
        assert second.run_view(run["id"])["state"] == RunState.INTERRUPTED
        state = second.devices.get(device["id"])
        assert state.ready.wait(TIMEOUT)
        again = second.get_device(device["id"])
        assert again["status"] == "ready" and again["pid"] not in (None, proc.pid) and again["simulator"] == slow
    finally:
        second.close()
    assert state.proc is None and second.get_device(device["id"])["status"] == "stopped"
    wait_for(lambda: service_threads() - before, lambda left: not left, timeout=30.0)
    with Store(db) as store:
        assert [d["id"] for d in store.list_devices()] == [device["id"]]


def test_device_ids_and_the_reconstruction_interval(tmp_path):
    assert device_id_of("device:3") == 3
    assert device_id_of("device:x") is None and device_id_of("socket://127.0.0.1:9") is None
    reconstructions = Reconstructions(None, None, tmp_path)
    assert reconstructions.every_of({"planned": 30, "options": {}}) == MIN_EVERY
    assert reconstructions.every_of({"planned": 50_001, "options": None}) == 10_001  # a fifth, rounded up
    assert reconstructions.every_of({"planned": 30, "options": {"every": 200}}) == 200
    assert Reconstructions(None, None, tmp_path, every=500).every_of({"planned": 50_001, "options": {}}) == 500
    assert reconstructions.table_path(4) == tmp_path / "run-4.binary"
