"""Failing runs leave nothing behind in a real ``gonio serve`` process: no thread, no descriptor, no memory.

The service is a child process (``gonio serve``), so its threads, open
descriptors and resident memory are read from ``/proc/PID``.  The device is
a port nobody listens on (``socket://127.0.0.1:1``): every run fails at
its connect.  After a few warm-up runs (the server's worker threads, SQLite's
caches, the first imports) the figures are the baseline; :data:`RUNS` more
failing runs must leave each within 10 % of it.

``GONIO_LIFETIME_RUNS=200`` runs the issue's full count (some 20-35 s) and
prints the figures::

    GONIO_LIFETIME_RUNS=200 python -m pytest -s tests/test_run_lifetime.py
"""

from __future__ import annotations

import os
import time

import pytest

from gonio.acquisition.planner import make_plan

from api_support import ServeProcess, client

#: Failing runs measured after the warm-up (each takes some 50-100 ms through the API).
RUNS = int(os.environ.get("GONIO_LIFETIME_RUNS", "100"))
WARM_UP = 8
NOWHERE = "socket://127.0.0.1:1"  # nothing listens on port 1: the connect is refused
#: How much a figure may grow over the runs: 10 %, and at least one thread or descriptor.
SHARE = 0.10

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc (Linux)")


def figures(pid):
    """``{"threads", "fds", "rss_mb"}`` of process ``pid``."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        rss_kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return {"threads": len(os.listdir(f"/proc/{pid}/task")), "fds": len(os.listdir(f"/proc/{pid}/fd")),
            "rss_mb": rss_kb / 1024}


def fail_runs(http, plan_id, device_id, count, timeout=30.0):
    """Create and start ``count`` runs one after the other, each waited for until it has failed."""
    for _ in range(count):
        response = http.post("/runs", json={"plan_id": plan_id, "device_id": device_id})
        assert response.status_code == 201, response.text
        run_id = response.json()["id"]
        response = http.post(f"/runs/{run_id}/start")
        assert response.status_code == 200, response.text
        deadline = time.monotonic() + timeout
        while (run := http.get(f"/runs/{run_id}").json())["state"] != "failed":
            assert run["state"] == "running" and time.monotonic() < deadline, run
            time.sleep(0.01)
        assert "DeviceConnectionError" in run["reason"], run


def settled(pid, limit, timeout=10.0):
    """The process's figures once its threads are down to ``limit`` (or after ``timeout``)."""
    deadline = time.monotonic() + timeout
    while True:
        now = figures(pid)
        if now["threads"] <= limit or time.monotonic() > deadline:
            return now
        time.sleep(0.05)


def test_failing_runs_leave_threads_descriptors_and_memory_flat(tmp_path):
    plan = make_plan(0.002, seed=3).to_dict()
    plan["entries"] = plan["entries"][:30]
    serve = ServeProcess(tmp_path / "gonio.sqlite")
    try:
        pid = serve.proc.pid
        with client(serve.url) as http:
            response = http.post("/devices", json={"url": NOWHERE})
            assert response.status_code == 201, response.text
            device_id = response.json()["id"]
            response = http.post("/plans", json={"file": plan})
            assert response.status_code == 201, response.text
            plan_id = response.json()["id"]

            fail_runs(http, plan_id, device_id, WARM_UP)
            start = settled(pid, 0, timeout=1.0)
            t0 = time.perf_counter()
            fail_runs(http, plan_id, device_id, RUNS)
            seconds = time.perf_counter() - t0
            allowed = {key: value * (1 + SHARE) for key, value in start.items()}
            allowed["threads"] = max(allowed["threads"], start["threads"] + 1)
            allowed["fds"] = max(allowed["fds"], start["fds"] + 1)
            end = settled(pid, allowed["threads"])
            assert len(http.get("/runs").json()) == WARM_UP + RUNS
    finally:
        serve.stop()
    print(f"\n{RUNS} failing runs in {seconds:.1f} s ({1000 * seconds / RUNS:.0f} ms each): "
          f"threads {start['threads']} -> {end['threads']}, descriptors {start['fds']} -> {end['fds']}, "
          f"RSS {start['rss_mb']:.0f} -> {end['rss_mb']:.0f} MB")
    for key in ("threads", "fds", "rss_mb"):
        assert end[key] <= allowed[key], (key, start, end)
