"""Start, pause, resume and abort through the API from every run state: the allowed ones work, the others 409.

The store is prepared before the server starts: three simulator and port
devices, a long and a short plan, and three runs left ``running`` as a
service that died leaves them, which the server marks ``interrupted`` on
start.  Devices: a simulator at ``--speed 0`` (runs complete in a moment), a
slow one (``speed`` 0.05: a run stays running for many seconds, long enough
to act on it) and a port nobody listens on (runs fail at once).
"""

from __future__ import annotations

import pytest

from gonio.acquisition.planner import make_plan
from gonio.acquisition.states import ALLOWED_ACTIONS, RunState
from gonio.acquisition.store import Store

from api_support import client, thread_server, wait_for_run

ACTIONS = ("start", "pause", "resume", "abort")
SIMULATOR = {"material": "glossy-plastic", "noise": True, "seed": 0}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    db = tmp_path_factory.mktemp("states") / "gonio.sqlite"
    plan = make_plan(0.002, seed=3).to_dict()
    short = dict(plan, entries=plan["entries"][:30])
    with Store(db) as store:
        fast = store.add_device("simulator", dict(SIMULATOR, speed=0.0))
        slow = store.add_device("simulator", dict(SIMULATOR, speed=0.05))
        dead = store.add_device("port", {"url": "socket://127.0.0.1:9"})
        long_plan, short_plan = store.add_plan(plan), store.add_plan(short)
        interrupted = []
        for _ in range(3):
            run_id = store.create_run(short_plan, f"device:{fast}")
            store.set_state(run_id, "running")
            interrupted.append(run_id)
    with thread_server(db) as (url, app):
        assert app.state.service.interrupted == interrupted
        with client(url) as http:
            yield {"http": http, "fast": fast, "slow": slow, "dead": dead, "long": long_plan, "short": short_plan,
                   "interrupted": interrupted}


def new_run(s, plan, device):
    response = s["http"].post("/runs", json={"plan_id": s[plan], "device_id": s[device]})
    assert response.status_code == 201, response.text
    return response.json()["id"]


def act(s, run_id, action, expect_state=None):
    response = s["http"].post(f"/runs/{run_id}/{action}")
    assert response.status_code == 200, (action, response.text)
    if expect_state is not None:
        assert response.json()["state"] in expect_state, (action, response.json())
    return response.json()


def refused(s, run_id, state):
    """Every action the state does not allow is a 409 naming the state and what it allows."""
    assert s["http"].get(f"/runs/{run_id}").json()["state"] == state
    for action in ACTIONS:
        if action in ALLOWED_ACTIONS[state]:
            continue
        response = s["http"].post(f"/runs/{run_id}/{action}")
        assert response.status_code == 409, (state, action, response.text)
        body = response.json()
        assert body["state"] == state and body["allowed"] == list(ALLOWED_ACTIONS[state]), body
        assert f"is {state}: cannot {action}" in body["detail"], body["detail"]
    assert s["http"].get(f"/runs/{run_id}").json()["state"] == state, "a refused action changed the state"


def until(s, run_id, *states):
    return wait_for_run(s["http"], run_id, lambda r: r["state"] in states)


def test_every_state_is_covered():
    assert set(RunState) == {"created", "running", "paused", "completed", "aborted", "failed", "interrupted"}


def test_created_running_paused(server):
    s = server
    first = new_run(s, "long", "slow")
    refused(s, first, "created")
    act(s, first, "start", {"running"})
    refused(s, first, "running")
    busy = new_run(s, "short", "slow")  # the device is taken
    response = s["http"].post(f"/runs/{busy}/start")
    assert response.status_code == 409 and f"busy with run {first}" in response.json()["detail"]
    act(s, first, "pause", {"paused"})
    refused(s, first, "paused")
    act(s, first, "resume", {"running"})
    act(s, first, "pause", {"paused"})
    act(s, first, "start", {"running"})  # start on a paused run resumes it
    act(s, first, "abort", {"aborted"})
    refused(s, first, "aborted")
    run = s["http"].get(f"/runs/{first}").json()
    assert 0 < run["progress"]["done"] < run["progress"]["planned"] and run["reason"] == "aborted through the API"

    act(s, busy, "abort", {"aborted"})  # created -> aborted
    paused = new_run(s, "long", "slow")
    act(s, paused, "start", {"running"})
    act(s, paused, "pause", {"paused"})
    response = s["http"].post(f"/runs/{paused}/abort", json={"reason": "enough for today"})
    assert response.status_code == 200 and response.json()["state"] == "aborted"
    assert response.json()["reason"] == "enough for today"
    events = s["http"].get(f"/runs/{paused}/events").json()["events"]
    assert [e["data"]["state"] for e in events if e["kind"] == "state"] == ["created", "running", "paused", "aborted"]


def test_completed(server):
    s = server
    run_id = new_run(s, "short", "fast")
    act(s, run_id, "start")
    until(s, run_id, "completed")
    refused(s, run_id, "completed")


def test_failed(server):
    s = server
    run_id = new_run(s, "short", "dead")
    act(s, run_id, "start")
    run = until(s, run_id, "failed")
    assert "DeviceConnectionError" in run["reason"]
    refused(s, run_id, "failed")
    act(s, run_id, "resume", {"running", "failed"})
    until(s, run_id, "failed")
    act(s, run_id, "start", {"running", "failed"})
    until(s, run_id, "failed")
    act(s, run_id, "abort", {"aborted"})


def test_interrupted(server):
    s = server
    first, second, third = s["interrupted"]
    for run_id in s["interrupted"]:
        refused(s, run_id, "interrupted")
    act(s, first, "resume", {"running", "completed"})
    until(s, first, "completed")
    act(s, second, "start", {"running", "completed"})
    until(s, second, "completed")
    act(s, third, "abort", {"aborted"})
    readings = s["http"].get(f"/runs/{first}/readings").json()["readings"]
    assert len(readings) == len({r["entry"] for r in readings}) == 30
