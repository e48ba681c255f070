"""The dashboard's side of the service over HTTP: its page and files, and the read-only endpoints it uses.

A real uvicorn server in a thread over a real store, and a simulator process
the service launches; the run is the first 1,500 entries of a 0.5 % plan of
the built-in glossy plastic, with an online estimate every 500 readings (a
version is skipped when the readings outrun it).
"""

from __future__ import annotations

import time

import pytest

from gonio.devices.rig_model import RigModel

from api_support import client, cut_plan, thread_server, wait_for_run

MATERIAL = "glossy-plastic"
ENTRIES = 1500


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    db = tmp_path_factory.mktemp("dashboard") / "gonio.sqlite"
    with thread_server(db) as (url, app):
        yield url


def test_the_page_and_its_files(server):
    with client(server, token=None) as http:
        page = http.get("/", headers={"Accept": "text/html,application/xhtml+xml,*/*;q=0.8"})
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert 'src="static/app.js"' in page.text and "no-cache" in page.headers["cache-control"]
        # a client that does not ask for HTML still gets the service's description
        about = http.get("/")
        assert about.headers["content-type"] == "application/json" and about.json()["service"] == "gonio"
        for name, kind in (("app.js", "javascript"), ("api.js", "javascript"), ("plots.js", "javascript"),
                           ("style.css", "text/css")):
            response = http.get(f"/static/{name}")
            assert response.status_code == 200 and kind in response.headers["content-type"], name
            assert response.headers["cache-control"] == "no-cache"
        assert http.get("/static/nothing.js").status_code == 404
        # everything the page loads is served here: nothing from another host (labs are offline)
        for name in ("index.html", "app.js", "api.js", "plots.js", "style.css"):
            text = http.get("/" if name == "index.html" else f"/static/{name}",
                            headers={"Accept": "text/html"}).text
            assert "http://" not in text.replace('"http://www.w3.org/2000/svg"', "") and "https://" not in text, name
        materials = http.get("/materials").json()["materials"]  # the built-ins, then the 159 shipped ones
        assert materials[:3] == ["glossy-plastic", "rough-metal", "fabric"] and len(materials) == 3 + 159
        assert "merl/dark-red-paint" in materials and "nielsen/bluebook" in materials


def test_history_and_coverage_of_a_run(server):
    with client(server) as http:
        assert http.get("/runs/99/history").status_code == 404
        assert http.get("/runs/99/coverage").status_code == 404
        assert http.get("/runs/0/coverage").status_code == 422
        plan = http.post("/plans", json={"rate": 0.005, "seed": 2}).json()
        plan_id = cut_plan(http, plan["id"], ENTRIES)
        device = http.post("/devices", json={"simulator": {"material": MATERIAL, "speed": 0}}).json()
        run = http.post("/runs", json={"plan_id": plan_id, "device_id": device["id"], "reference": MATERIAL,
                                       "every": 500}).json()

        first = http.get(f"/runs/{run['id']}/coverage").json()
        assert first["reach"] in ("pending", "ready") and first["planned_cells"] == ENTRIES
        if first["reach"] == "pending":  # the rig's reach is computed off the request, about 3 s
            assert first["valid"] is first["unreachable"] is first["unreachable_cells"] is None
        deadline = time.monotonic() + 60
        while (before := http.get(f"/runs/{run['id']}/coverage").json())["reach"] == "pending":
            assert time.monotonic() < deadline, "the rig's reach was never computed"
            time.sleep(0.2)
        assert before["reach"] == "ready" and before["reach_error"] is None
        assert before["shape"] == [90, 90] and before["readings"] == before["measured_cells"] == 0
        assert before["planned_cells"] == ENTRIES
        assert sum(map(sum, before["planned"])) == ENTRIES
        # the rig's reach, binned: the same count the rig report gives
        report = RigModel.default().unreachable_report()
        assert before["unreachable_cells"] == sum(map(sum, before["unreachable"])) == report["unreachable"]
        assert sum(map(sum, before["valid"])) == report["valid"]
        assert all(0 <= u <= v <= 180 for ur, vr in zip(before["unreachable"], before["valid"])
                   for u, v in zip(ur, vr))
        assert http.get(f"/runs/{run['id']}/history").json() == {"run_id": run["id"], "estimates": [], "final": None}

        assert http.post(f"/runs/{run['id']}/start").status_code == 200
        final = wait_for_run(http, run["id"], lambda r: r["state"] != "running" and (r["estimate"] or {}).get("final"))
        assert final["state"] == "completed"

        after = http.get(f"/runs/{run['id']}/coverage").json()
        assert after["readings"] == after["measured_cells"] == ENTRIES
        assert after["measured"] == after["planned"]  # every planned cell measured, in its bin
        assert http.get(f"/runs/{run['id']}/coverage").json() == after  # cached per readings count: the same

        history = http.get(f"/runs/{run['id']}/history").json()
        estimates = history["estimates"]
        # a version is skipped when readings came faster than it was reconstructed; the last one is at the end
        assert len(estimates) >= 1, history
        assert [e["readings"] for e in estimates] == sorted(e["readings"] for e in estimates)
        assert estimates[-1]["readings"] == ENTRIES
        assert [e["version"] for e in estimates] == list(range(1, len(estimates) + 1))
        assert all(e["psnr"] > 10 and e["log_rmse"] > 0 and e["held_out"] > 0 for e in estimates)
        events = http.get(f"/runs/{run['id']}/events").json()["events"]
        assert [e["event_id"] for e in estimates] == [e["id"] for e in events if e["kind"] == "estimate"]
        assert history["final"]["readings"] == ENTRIES
        assert history["final"]["metrics"]["render_psnr"] == pytest.approx(final["metrics"]["render_psnr"])
