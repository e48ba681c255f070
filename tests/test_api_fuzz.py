"""schemathesis over a real uvicorn server with the token: no 5xx and no answer the schema does not declare.

The service is the real app over a real SQLite store, seeded with a plan, a
port device nobody listens on and a run, so ids 1 lead somewhere.  What
:mod:`fuzz_support` leaves out, and why, is in its docstring.  Bounded for
the suite (a few examples per operation and mode, well under a minute);
``GONIO_FUZZ_EXAMPLES=N`` raises the examples per operation and mode, and
``GONIO_FUZZ_REPORT=FILE`` writes the report as JSON -- the large run::

    GONIO_FUZZ_EXAMPLES=230 GONIO_FUZZ_PLANS=30 GONIO_FUZZ_REPORT=benchmarks/results/api_fuzz.json \\
        python -m pytest -q -s tests/test_api_fuzz.py    # 11,059 requests, 0 failures, 3 min
"""

from __future__ import annotations

import json
import os

import pytest

from gonio.acquisition.planner import make_plan

from api_support import TOKEN, client, thread_server
from fuzz_support import fuzz

EXAMPLES = int(os.environ.get("GONIO_FUZZ_EXAMPLES", "6"))
PLANS = int(os.environ.get("GONIO_FUZZ_PLANS", "2"))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    plan = make_plan(0.0005, seed=2).to_dict()
    plan["entries"] = plan["entries"][:20]
    (folder / "materials").mkdir()
    with thread_server(folder / "gonio.sqlite", materials_dir=folder / "materials") as (url, app):
        with client(url) as http:
            assert http.post("/plans", json={"file": plan}).status_code == 201
            assert http.post("/devices", json={"url": "socket://127.0.0.1:9"}).status_code == 201
            assert http.post("/runs", json={"plan_id": 1, "device_id": 1}).status_code == 201
        yield url, folder


def test_schemathesis_finds_no_server_error_and_no_schema_violation(server):
    url, folder = server
    report = fuzz(url, TOKEN, max_examples=EXAMPLES, plan_examples=PLANS)
    summary = {key: report[key] for key in ("requests", "by_status", "skipped_simulators", "seconds")}
    print(f"\nschemathesis: {json.dumps(summary)}")
    if os.environ.get("GONIO_FUZZ_REPORT"):
        with open(os.environ["GONIO_FUZZ_REPORT"], "w", encoding="utf-8") as f:
            command = (f"GONIO_FUZZ_EXAMPLES={EXAMPLES} GONIO_FUZZ_PLANS={PLANS} GONIO_FUZZ_REPORT=FILE "
                       "python -m pytest -q -s tests/test_api_fuzz.py")
            json.dump({"command": command, "max_examples": EXAMPLES, "plan_examples": PLANS, **report}, f,
                      indent=1)
            f.write("\n")
    assert report["failures"] == [], json.dumps(report["failures"][:5], indent=1)
    assert not any(status >= 500 for status in report["by_status"])
    assert report["requests"] >= 20 * EXAMPLES  # every operation was reached, not just a few
    assert len(report["by_operation"]) >= 24
    with client(url) as http:  # the service is still whole
        assert http.get("/").status_code == 200 and http.get("/runs/1").json()["plan_id"] == 1
    assert sorted(p.name for p in (folder / "materials").iterdir()) == []
