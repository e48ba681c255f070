"""Event streams share one reader of the events table and still send every event once, in order.

A real uvicorn server in a thread over a real store; events are written
straight into the service's store (as the online reconstruction or another
process would), so what is tested is the feed: history older than its
in-memory window (read from the table), the window, live events, the run
filter, and many streams at once.
"""

from __future__ import annotations

import json
import threading

import pytest

from gonio.api import events as events_module

from api_support import TIMEOUT, client, read_sse, thread_server

STREAMS = 12


@pytest.fixture()
def served(tmp_path, monkeypatch):
    monkeypatch.setattr(events_module, "WINDOW", 7)  # history soon falls out of the window
    monkeypatch.setattr(events_module, "PAGE", 5)
    with thread_server(tmp_path / "gonio.sqlite") as (url, app):
        with client(url) as http:
            plan = http.post("/plans", json={"rate": 0.001}).json()
            device = http.post("/devices", json={"url": "socket://127.0.0.1:9"}).json()
            runs = [http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"]}).json()["id"]
                    for _ in range(2)]
        yield url, app.state.service.store, runs


def follow(url, path, count, into, ready):
    """Read ``count`` stored events of the stream at ``path`` into ``into`` (a list of (id, run_id, kind))."""
    with client(url, token=None, timeout=TIMEOUT) as http:
        with http.stream("GET", path) as response:
            assert response.status_code == 200
            ready.set()
            for event in read_sse(response, lambda e: len(into) >= count):
                if "id" in event:
                    data = json.loads(event["data"])
                    assert str(data["id"]) == event["id"] and data["kind"] == event["event"]
                    into.append((data["id"], data["run_id"], data["kind"]))


def test_streams_get_history_beyond_the_window_and_live_events_once_in_order(served):
    url, store, (run_a, run_b) = served
    for i in range(40):  # history: far more than the window, both runs interleaved
        store.add_event(run_a if i % 3 else run_b, "note", {"i": i})
    history = store.events(None, 0, 10_000)
    live_count = 30
    expected_all = len(history) + live_count
    expected_a = sum(1 for e in history if e["run_id"] == run_a) + sum(1 for i in range(live_count) if i % 2)

    streams = []
    for k in range(STREAMS):
        path, count = ("/events", expected_all) if k % 2 else (f"/runs/{run_a}/events/stream", expected_a)
        got, ready = [], threading.Event()
        thread = threading.Thread(target=follow, args=(url, path, count, got, ready), daemon=True)
        thread.start()
        streams.append((path, count, got, ready, thread))
    for *_, ready, _thread in streams:
        assert ready.wait(TIMEOUT)
    for i in range(live_count):  # live, while the streams read history and wait
        store.add_event(run_a if i % 2 else run_b, "note", {"live": i})
    every = store.events(None, 0, 10_000)
    for path, count, got, _ready, thread in streams:
        thread.join(TIMEOUT)
        assert not thread.is_alive(), f"{path} got {len(got)} of {count} events"
        wanted = [(e["id"], e["run_id"], e["kind"]) for e in every
                  if path == "/events" or e["run_id"] == run_a]
        assert got == wanted  # every event once, in id order, only the run's on a run stream


def test_a_stream_from_latest_gets_only_new_events(served):
    url, store, (run_a, _run_b) = served
    for i in range(20):
        store.add_event(run_a, "note", {"i": i})
    newest = store.last_event_id()
    got, ready = [], threading.Event()
    thread = threading.Thread(target=follow, args=(url, "/events?after=latest", 3, got, ready), daemon=True)
    thread.start()
    assert ready.wait(TIMEOUT)
    ids = [store.add_event(run_a, "note", {"new": i}) for i in range(3)]
    thread.join(TIMEOUT)
    assert [g[0] for g in got] == ids and min(ids) > newest
