"""``gonio serve`` killed with SIGKILL mid-run, started again on the same store: nothing lost, nothing twice.

The service launched the simulator of the device itself; the simulator ends
with the killed service (its stdin pipe closes), and the restarted service
launches a new one, marks the run interrupted, and a resume completes it
with exactly one reading per plan entry.  A SIGTERM during a second run is a graceful stop:
the open event stream ends, the run is left interrupted (resumable), the
simulator is stopped and the status is 0.
"""

from __future__ import annotations

import os
import signal
import threading
import time

from gonio.acquisition.store import Store

from api_support import ServeProcess, client, cut_plan, read_sse, wait_for_run

ENTRIES = 3000


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_kill_9_mid_run_then_resume(tmp_path):
    db = tmp_path / "gonio.sqlite"
    first = ServeProcess(db)
    orphan = None
    try:
        with client(first.url) as http:
            base = http.post("/plans", json={"rate": 0.005, "seed": 1}).json()["id"]
            plan_id = cut_plan(http, base, ENTRIES)
            device = http.post("/devices", json={"simulator": {"material": "glossy-plastic", "speed": 0}}).json()
            orphan = device["pid"]
            run = {"plan_id": plan_id, "device_id": device["id"], "every": 1000}
            run_id = http.post("/runs", json=run).json()["id"]
            assert http.post(f"/runs/{run_id}/start").status_code == 200
            wait_for_run(http, run_id, lambda r: r["progress"]["done"] >= 300, interval=0.01)
        first.stop(signal.SIGKILL)
        assert first.proc.returncode == -signal.SIGKILL
        # the simulator ends with the service that started it (the pipe to its stdin closed), by itself
        deadline = time.monotonic() + 10
        while alive(orphan) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(orphan), "a service killed with SIGKILL left its simulator running"

        second = ServeProcess(db)
        try:
            with client(second.url) as http:
                run = http.get(f"/runs/{run_id}").json()
                assert run["state"] == "interrupted", run
                assert "resume" in run["allowed"] and "service stopped" in run["reason"]
                done_before = run["progress"]["done"]
                assert 300 <= done_before < ENTRIES
                relaunched = wait_device(http, device["id"])
                assert relaunched["pid"] != orphan and relaunched["url"] != device["url"]

                assert http.post(f"/runs/{run_id}/resume").status_code == 200
                run = wait_for_run(http, run_id, lambda r: r["state"] != "running" and r["estimate"]
                                   and r["estimate"]["final"])
                assert run["state"] == "completed" and run["progress"]["done"] == ENTRIES
                readings = http.get(f"/runs/{run_id}/readings", params={"limit": 10000}).json()["readings"]
                entries = [r["entry"] for r in readings]
                planned = {e["entry"]: e["cell"] for e in http.get(f"/plans/{plan_id}/entries").json()}
                assert len(entries) == len(set(entries)) == ENTRIES, "a reading was lost or stored twice"
                assert set(entries) == set(planned) and all(r["cell"] == planned[r["entry"]] for r in readings)
                events = http.get(f"/runs/{run_id}/events", params={"limit": 10000}).json()["events"]
                states = [e["data"]["state"] for e in events if e["kind"] == "state"]
                assert states == ["created", "running", "interrupted", "running", "completed"]
                table = http.get(f"/runs/{run_id}/table")
                assert table.status_code == 200 and table.headers["x-gonio-estimate-final"] == "true"
                simulator = relaunched["pid"]

                # a graceful stop in the middle of another run, with an event stream open
                other = http.post("/runs", json={"plan_id": plan_id, "device_id": device["id"]}).json()["id"]
                assert http.post(f"/runs/{other}/start").status_code == 200
                wait_for_run(http, other, lambda r: r["progress"]["done"] >= 200, interval=0.01)
                stream = {"events": 0, "ended": False}

                def follow():
                    with client(second.url, token=None) as watcher:
                        with watcher.stream("GET", "/events") as response:
                            for _ in read_sse(response, lambda e: False):
                                stream["events"] += 1
                    stream["ended"] = True

                follower = threading.Thread(target=follow, daemon=True)
                follower.start()
                time.sleep(0.5)
        finally:
            status = second.stop()
        assert status == 0, second.proc.stderr.read()
        follower.join(10)
        assert stream["ended"] and stream["events"] > 0, stream
        assert not alive(simulator), "a graceful stop left the simulator running"
        with Store(db) as store:
            run = store.get_run(other)
            assert run["state"] == "interrupted" and 200 <= run["readings"] < ENTRIES, run
            assert run["reason"] == "the service shut down"
    finally:
        if first.proc.poll() is None:
            first.proc.kill()
        if orphan is not None and alive(orphan):
            os.kill(orphan, signal.SIGKILL)


def wait_device(http, device_id, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        device = http.get(f"/devices/{device_id}").json()
        if device["status"] != "starting":
            assert device["status"] == "ready", device
            return device
        time.sleep(0.05)
    raise AssertionError("the simulator was not relaunched")
