"""A whole run through the HTTP API: plan, a simulator the service launches, run, 20 pollers, SSE, downloads.

A real uvicorn server (in a thread) over a real store; the simulator is a
``gonio sim`` process the service starts for the device; the run is a
0.5 % plan of the built-in glossy plastic (about 4,400 readings, a few
seconds at ``--speed 0``) with an online reconstruction every 1,000
readings, so that the pollers run while it acquires and reconstructs.
"""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest
from PIL import Image

from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import read_merl
from gonio.reconstruction.metrics import evaluate

from api_support import TIMEOUT, client, read_sse, thread_server, wait_for_run

MATERIAL = "glossy-plastic"
POLLERS = 20
#: Seconds the whole run may take, from start to its final table.
RUN_TIMEOUT = 300.0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    db = tmp_path_factory.mktemp("run") / "gonio.sqlite"
    with thread_server(db) as (url, app):
        yield url, app


class Poller(threading.Thread):
    """Polls ``GET /runs/{id}`` until the final table is out; records statuses, readings done and latencies."""

    def __init__(self, url, run_id, stop):
        super().__init__(daemon=True)
        self.url, self.run_id, self.stop = url, run_id, stop
        self.statuses, self.done, self.latencies, self.errors = [], [], [], []

    def run(self):
        with client(self.url, token=None) as http:
            while not self.stop.is_set():
                t0 = time.perf_counter()
                try:
                    response = http.get(f"/runs/{self.run_id}")
                except Exception as error:  # recorded, the test fails on it
                    self.errors.append(repr(error))
                    return
                self.latencies.append(time.perf_counter() - t0)
                self.statuses.append(response.status_code)
                if response.status_code == 200:
                    self.done.append(response.json()["progress"]["done"])
                time.sleep(0.01)


def test_a_run_through_the_api(server, tmp_path):
    url, app = server
    with client(url) as http:
        made = http.post("/plans", json={"rate": 0.005, "block": [10, 10, 10], "seed": 1})
        assert made.status_code == 201, made.text
        plan = made.json()
        stored = http.get(f"/plans/{plan['id']}/file").json()
        assert plan["entries"] == plan["cells_planned"] == len(stored["entries"]) == stored["counts"]["planned"]
        assert plan["cells_unreachable"] == stored["counts"]["unreachable"]
        assert plan["estimated_seconds"] == stored["estimated_seconds"] and plan["estimated"].endswith("min")
        assert plan["full_grid_seconds"] == stored["full_grid_seconds"] > plan["estimated_seconds"]
        assert plan["travel_saved_seconds"] == stored["travel_saved"]["seconds"] > 0
        assert http.get(f"/plans/{plan['id']}").json() == plan
        assert len(http.get(f"/plans/{plan['id']}", params={"entries": "true"}).json()["entries"]) == plan["entries"]

        device = http.post("/devices", json={"simulator": {"material": MATERIAL, "noise": True, "speed": 0}})
        assert device.status_code == 201, device.text
        device = device.json()
        assert device["status"] == "ready" and device["url"].startswith("socket://127.0.0.1:")
        assert http.get("/devices").json()[0]["id"] == device["id"]

        run = http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"], "reference": MATERIAL,
                                       "every": 1000})
        assert run.status_code == 201, run.text
        run_id = run.json()["id"]
        assert run.json()["state"] == "created" and run.json()["allowed"] == ["start", "abort"]

        # A live event stream from before the start, until the run completes.
        streamed = []

        def follow():
            with client(url, token=None, timeout=TIMEOUT) as watcher:
                with watcher.stream("GET", f"/runs/{run_id}/events/stream") as response:
                    assert response.headers["content-type"].startswith("text/event-stream")
                    # until the final table: a fast run may complete before its first online estimate,
                    # whose last held-out estimate then comes just before the final table
                    for event in read_sse(response, lambda e: e.get("event") == "reconstruction"):
                        streamed.append(event)

        follower = threading.Thread(target=follow, daemon=True)
        follower.start()
        stop = threading.Event()
        pollers = [Poller(url, run_id, stop) for _ in range(POLLERS)]
        for poller in pollers:
            poller.start()
        started = http.post(f"/runs/{run_id}/start")
        assert started.status_code == 200, started.text
        # a second run on the busy device is refused
        other = http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"]}).json()["id"]
        busy = http.post(f"/runs/{other}/start")
        assert busy.status_code in (200, 409), busy.text
        if busy.status_code == 409:
            assert "busy with run" in busy.json()["detail"]
        else:  # the first run was already over
            http.post(f"/runs/{other}/abort")
        # the whole run and its final table, not one step of it: 90 s (api_support.TIMEOUT) was not always enough
        # on a loaded 2-core machine, where the 20 pollers share the server's process (74 s to acquire once)
        final = wait_for_run(http, run_id, lambda r: r["state"] != "running" and (r["estimate"] or {}).get("final"),
                             timeout=RUN_TIMEOUT)
        stop.set()
        for poller in pollers:
            poller.join(30)
        follower.join(30)

    assert final["state"] == "completed"
    assert final["progress"]["done"] == final["progress"]["planned"] == plan["entries"]
    # 2 dB under the lowest final Metric 1 of this plan on simulator seeds 0, 1, 2 (38.18, 38.18, 38.10 dB;
    # no bench has the case)
    assert final["progress"]["eta_s"] == 0 and final["metrics"]["render_psnr"] > 36.1
    assert final["estimate"]["error_estimate"]["log_rmse"] > 0
    assert final["estimate"]["estimated_render_psnr"] > 20 and final["estimate"]["estimated_render_psnr_of"] == \
        "final table" and "truth" in final["estimate"]["estimated_render_psnr_covers"]

    # 20 pollers while it acquired and reconstructed: every answer 200, readings done never decreasing
    latencies = sorted(t for p in pollers for t in p.latencies)
    assert not any(p.errors for p in pollers), [p.errors for p in pollers]
    assert all(status == 200 for p in pollers for status in p.statuses)
    assert all(a <= b for p in pollers for a, b in zip(p.done, p.done[1:]))
    assert sum(len(p.done) for p in pollers) > 10 * POLLERS
    assert any(0 < d < plan["entries"] for p in pollers for d in p.done), "no poll saw the run in progress"
    p50, p99 = latencies[len(latencies) // 2], latencies[int(0.99 * (len(latencies) - 1))]
    print(f"\n{len(latencies)} polls by {POLLERS} pollers: p50 {p50 * 1000:.1f} ms, p99 {p99 * 1000:.1f} ms")

    with client(url) as http:
        # the final table, scored against the truth
        response = http.get(f"/runs/{run_id}/table")
        assert response.status_code == 200 and response.headers["x-gonio-estimate-final"] == "true"
        path = tmp_path / "final.binary"
        path.write_bytes(response.content)
        metrics = evaluate(builtin_table(MATERIAL), read_merl(path))
        print(f"final table: render PSNR {metrics['render_psnr']:.2f} dB, log RMSE {metrics['log_rmse']:.4f}")
        assert metrics["render_psnr"] > 36.1 and metrics["log_rmse"] < 1.0
        assert metrics["render_psnr"] == pytest.approx(final["metrics"]["render_psnr"], abs=1e-6)

        # readings, paged by id, then the exports
        readings, after = [], 0
        while True:
            page = http.get(f"/runs/{run_id}/readings", params={"after": after, "limit": 1000}).json()
            readings += page["readings"]
            if page["next"] is None:
                break
            after = page["next"]
        ids = [r["id"] for r in readings]
        assert ids == sorted(ids) and len(readings) == plan["entries"]
        assert len({r["entry"] for r in readings}) == len(readings)
        assert {r["entry"] for r in readings} == {e["entry"] for e in stored["entries"]}
        csv = http.get(f"/runs/{run_id}/readings.csv")
        assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
        assert len(csv.text.strip().splitlines()) == plan["entries"] + 1
        npz = np.load(io.BytesIO(http.get(f"/runs/{run_id}/readings.npz").content))
        assert npz["cells"].shape == (plan["entries"],) and int(npz["run_id"]) == run_id

        # the renders
        for picture in ("render.png", "comparison.png"):
            response = http.get(f"/runs/{run_id}/{picture}")
            assert response.status_code == 200 and response.headers["content-type"] == "image/png", response.text
            image = Image.open(io.BytesIO(response.content))
            assert image.size[0] > 300 and image.size[1] > 100
            again = http.get(f"/runs/{run_id}/{picture}")
            assert again.content == response.content  # rendered once per estimate version

        # SSE: the live stream carried the state changes, with ids; Last-Event-ID resumes after one of them
        states = [json.loads(e["data"]) for e in streamed if e.get("event") == "state"]
        assert [s["data"]["state"] for s in states] == ["created", "running", "completed"]
        assert any(e.get("event") == "progress" for e in streamed)
        assert any(e.get("event") == "estimate" for e in streamed)
        ids = [int(e["id"]) for e in streamed if "id" in e]
        assert ids == sorted(ids) and len(ids) == len(set(ids))
        running_id = next(int(e["id"]) for e in streamed if e.get("event") == "state"
                          and json.loads(e["data"])["data"]["state"] == "running")
        stored_after = http.get(f"/runs/{run_id}/events", params={"after": running_id}).json()["events"]
        resumed = []
        with http.stream("GET", f"/runs/{run_id}/events/stream", headers={"Last-Event-ID": str(running_id)},
                         timeout=TIMEOUT) as response:
            for event in read_sse(response, lambda e: len(resumed) + 1 >= len(stored_after)):
                if "id" in event:
                    resumed.append(int(event["id"]))
        assert resumed == [e["id"] for e in stored_after][:len(resumed)] and resumed[0] > running_id
        everything = []
        with http.stream("GET", "/events", params={"after": 0}, timeout=TIMEOUT) as response:
            for event in read_sse(response, lambda e: "id" in e and int(e["id"]) >= stored_after[-1]["id"]):
                everything.append(event)
        assert {json.loads(e["data"])["run_id"] for e in everything if "id" in e} >= {run_id}
        # ?after=latest: none of the history, only what happens once the stream is open; a reconnect's
        # Last-Event-ID still wins over it (nothing in between lost)
        with http.stream("GET", "/events", params={"after": "latest"}, timeout=TIMEOUT) as response:
            fresh = http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"]}).json()["id"]
            seen = [e for e in read_sse(response, lambda e: "id" in e and json.loads(e["data"])["run_id"] == fresh)
                    if "id" in e]
        assert int(seen[0]["id"]) > stored_after[-1]["id"], seen[0]  # no history replayed (it starts at id 1)
        assert seen[-1]["event"] == "state" and json.loads(seen[-1]["data"])["data"]["state"] == "created"
        newest = int(seen[-1]["id"])
        with http.stream("GET", "/events", params={"after": "latest"}, headers={"Last-Event-ID": str(running_id)},
                         timeout=TIMEOUT) as response:
            first = next(e for e in read_sse(response, lambda e: "id" in e) if "id" in e)
        # the next event of any run after the header's id (this stream carries every run), not the newest
        assert running_id < int(first["id"]) <= stored_after[0]["id"] < newest, (first, running_id)
