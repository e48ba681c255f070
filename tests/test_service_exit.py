"""A service stopped while a run's final table is being made exits cleanly (no SIGABRT from the C++ FFT pool).

Each round runs, in a fresh process, gonio's service in a thread server, a
30-entry run on a simulator to completion, and the server's stop right
away, while the final table is being made: the process must exit with
status 0, its stored readings intact.  Before the exit joined the online
workers, about one round in three ended with ``terminate called without an
active exception`` and status 134.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from gonio.acquisition.store import Store

TESTS = Path(__file__).resolve().parent

SCRIPT = """
import sys, time
sys.path.insert(0, sys.argv[2])
from api_support import client, thread_server
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store

db = sys.argv[1]
plan = make_plan(0.002, seed=3).to_dict()
with Store(db) as store:
    device = store.add_device("simulator", {"material": "glossy-plastic", "speed": 0.0, "seed": 0})
    plan_id = store.add_plan(dict(plan, entries=plan["entries"][:30]))
with thread_server(db) as (url, app), client(url) as http:
    run = http.post("/runs", json={"plan_id": plan_id, "device_id": device}).json()["id"]
    http.post(f"/runs/{run}/start")
    deadline = time.monotonic() + 60
    while http.get(f"/runs/{run}").json()["state"] != "completed" and time.monotonic() < deadline:
        time.sleep(0.05)
print("stopping", flush=True)
"""


def test_a_stop_during_the_final_table_exits_cleanly(tmp_path):
    for round_ in range(3):
        db = tmp_path / f"round{round_}.sqlite"
        result = subprocess.run([sys.executable, "-c", SCRIPT, str(db), str(TESTS)], capture_output=True, text=True,
                                timeout=180)
        assert "terminate called" not in result.stderr, result.stderr[-2000:]
        assert result.returncode == 0 and "stopping" in result.stdout, (result.returncode, result.stderr[-2000:])
        with Store(db, read_only=True) as store:
            assert store.get_run(1)["state"] == "completed" and store.reading_count(1) == 30
