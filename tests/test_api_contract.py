"""The API's contract over a real uvicorn server: auth on every mutating endpoint, 4xx (never 500) for bad input.

Endpoints are enumerated from the app's OpenAPI schema, so an endpoint added
later is covered without editing this file.  The store holds one plan (an
edited plan file of a few entries), a port device nobody listens on and a
run; no simulator is needed.
"""

from __future__ import annotations

import os
import re
import stat

import httpx
import pytest

from gonio.acquisition.planner import make_plan
from gonio.api.app import create_app
from gonio.api.auth import MUTATING, token_path

from api_support import TOKEN, client, thread_server

UNKNOWN = 987654


@pytest.fixture(scope="module")
def plan_file():
    plan = make_plan(0.0005, seed=2).to_dict()
    plan["entries"] = plan["entries"][:20]
    return plan


@pytest.fixture(scope="module")
def server(tmp_path_factory, plan_file):
    db = tmp_path_factory.mktemp("contract") / "gonio.sqlite"
    with thread_server(db) as (url, app):
        with client(url) as http:
            plan = http.post("/plans", json={"file": plan_file})
            device = http.post("/devices", json={"url": "socket://127.0.0.1:9"})
            assert plan.status_code == device.status_code == 201, (plan.text, device.text)
            run = http.post("/runs", json={"plan_id": plan.json()["id"], "device_id": device.json()["id"]})
            assert run.status_code == 201, run.text
            yield {"url": url, "app": app, "plan": plan.json()["id"], "device": device.json()["id"],
                   "run": run.json()["id"], "schema": http.get("/openapi.json").json()}


def operations(schema, methods=None):
    """``(METHOD, path template, operation)`` of every operation of the schema."""
    found = []
    for path, items in schema["paths"].items():
        for method, operation in items.items():
            if methods is None or method.upper() in methods:
                found.append((method.upper(), path, operation))
    return found


def fill(path, value):
    return re.sub(r"\{[^}]+\}", str(value), path)


def test_openapi_and_docs_are_served(server):
    schema = server["schema"]
    for path in ("/devices", "/plans", "/plans/{plan_id}", "/runs", "/runs/{run_id}", "/runs/{run_id}/start",
                 "/runs/{run_id}/pause", "/runs/{run_id}/resume", "/runs/{run_id}/abort",
                 "/runs/{run_id}/readings", "/runs/{run_id}/readings.csv", "/runs/{run_id}/readings.npz",
                 "/runs/{run_id}/events", "/runs/{run_id}/events/stream", "/events", "/runs/{run_id}/table",
                 "/runs/{run_id}/render.png", "/runs/{run_id}/comparison.png", "/runs/{run_id}/export",
                 "/runs/{run_id}/provenance"):
        assert path in schema["paths"], path
    assert "bearer" in schema["components"]["securitySchemes"]
    for method, path, operation in operations(schema, MUTATING):
        assert operation.get("security"), f"{method} {path} does not declare the bearer token"
    assert httpx.get(server["url"] + "/docs").status_code == 200


def test_every_mutating_endpoint_needs_the_token(server):
    mutating = operations(server["schema"], MUTATING)
    assert len(mutating) >= 7
    for method, path, _ in mutating:
        url = server["url"] + fill(path, server["run"])
        missing = httpx.request(method, url, json={})
        assert missing.status_code == 401, (method, path, missing.text)
        assert missing.headers["www-authenticate"].startswith("Bearer"), (method, path)
        assert "Bearer" in missing.json()["detail"]
        other_scheme = httpx.request(method, url, json={}, headers={"Authorization": "Basic dXNlcjpwYXNz"})
        assert other_scheme.status_code == 401, (method, path)
        wrong = httpx.request(method, url, json={}, headers={"Authorization": "Bearer not-" + TOKEN})
        assert wrong.status_code == 403, (method, path, wrong.text)
        assert "token" in wrong.json()["detail"]
        # the token is checked before the body: a broken body without the token is still a 401
        broken = httpx.request(method, url, content=b"{not json", headers={"Content-Type": "application/json"})
        assert broken.status_code == 401, (method, path)


def test_gets_are_open(server):
    for _method, path, _ in operations(server["schema"], {"GET"}):
        if "stream" in path or path == "/events":
            continue  # endless; covered in test_api_run
        response = httpx.get(server["url"] + fill(path, 1))
        assert response.status_code not in (401, 403), (path, response.status_code)
        assert response.status_code < 500, (path, response.text)


def test_unknown_ids_are_404_naming_the_id(server):
    with client(server["url"]) as http:
        for method, path, _ in operations(server["schema"]):
            if "{" not in path:
                continue
            response = http.request(method, fill(path, UNKNOWN), headers={"Accept": "*/*"})
            assert response.status_code == 404, (method, path, response.text)
            assert str(UNKNOWN) in response.json()["detail"], (method, path, response.text)
        for body, what in (({"plan_id": UNKNOWN, "device_id": server["device"]}, "plan"),
                           ({"plan_id": server["plan"], "device_id": UNKNOWN}, "device")):
            response = http.post("/runs", json=body)
            assert response.status_code == 404 and f"no {what} with id {UNKNOWN}" in response.json()["detail"]


def test_malformed_bodies_are_4xx_with_a_message_never_500(server):
    with client(server["url"]) as http:
        for method, path, operation in operations(server["schema"], MUTATING):
            url = fill(path, server["run"])
            bodies = [b"{not json", b"[1, 2, 3]", b'"text"', b"\xff\xfe", b'{"unknown_field": 1}']
            if "requestBody" not in operation:
                continue
            for body in bodies:
                response = http.request(method, url, content=body, headers={"Content-Type": "application/json"})
                assert 400 <= response.status_code < 500, (method, path, body, response.text)
                detail = response.json()["detail"]
                assert isinstance(detail, str) and detail, (method, path, body)
        cases = [
            ("/plans", {"rate": 1.5}, "rate"),
            ("/plans", {"rate": 0}, "rate"),
            ("/plans", {"rate": "five"}, "rate"),
            ("/plans", {"rate": 0.01, "block": "10x10"}, "block"),
            ("/plans", {"rate": 0.01, "block": [10, 0, 10]}, "block"),
            ("/plans", {"rate": 0.01, "seed": -1}, "seed"),
            ("/plans", {"rate": 0.01, "seeed": 1}, "seeed"),
            ("/plans", {"rate": 0.01, "rig": {"name": "broken"}}, "rig"),
            ("/plans", {}, "rate"),
            ("/plans", {"file": {"format": "gonio-plan", "version": 1}}, "field"),
            ("/plans", {"rate": 0.01, "file": {}}, "rate"),
            ("/devices", {}, "url"),
            ("/devices", {"url": "socket://127.0.0.1:1", "simulator": {"material": "glossy-plastic"}}, "exactly one"),
            ("/devices", {"url": "nosuch://x"}, "url"),
            ("/devices", {"simulator": {"material": "unobtainium"}}, "unobtainium"),
            ("/devices", {"simulator": {"material": "/nonexistent/table.binary"}}, "reads no table files"),
            ("/devices", {"simulator": {"material": "glossy-plastic", "speed": -1}}, "speed"),
            ("/runs", {"plan_id": "one", "device_id": 1}, "plan_id"),
            ("/runs", {"plan_id": 1, "device_id": 1, "reference": "unobtainium"}, "reference"),
            ("/runs", {"plan_id": 1, "device_id": 1, "every": 0}, "every"),
            (f"/runs/{server['run']}/abort", {"reason": 5}, "reason"),
        ]
        for path, body, named in cases:
            response = http.post(path, json=body)
            assert response.status_code == 422, (path, body, response.text)
            assert named in response.json()["detail"], (path, body, response.json()["detail"])
        form = http.post("/plans", content=b"rate=0.05", headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert form.status_code == 422 and "application/json" in form.json()["detail"]
        duplicate = http.post("/devices", json={"url": "socket://127.0.0.1:9"})
        assert duplicate.status_code == 409 and f"device {server['device']}" in duplicate.json()["detail"]


def test_bad_query_parameters_are_422(server):
    with client(server["url"]) as http:
        run = server["run"]
        for url in (f"/runs/{run}/readings?limit=0", f"/runs/{run}/readings?limit=100001",
                    f"/runs/{run}/readings?after=-1", f"/runs/{run}/readings?after=x", f"/runs/{run}/events?limit=0",
                    "/runs/0", "/runs/abc", f"/plans/{server['plan']}?entries=maybe"):
            response = http.get(url)
            assert response.status_code == 422, (url, response.text)
            assert response.json()["detail"]
        bad_cursor = http.get("/events", headers={"Last-Event-ID": "yesterday"})
        assert bad_cursor.status_code == 422 and "Last-Event-ID" in bad_cursor.json()["detail"]
        for after in ("-1", "soon", "1.5"):
            for path in ("/events", f"/runs/{run}/events/stream"):
                bad_after = http.get(path, params={"after": after})
                assert bad_after.status_code == 422, (path, after, bad_after.text)
                assert "after" in bad_after.json()["detail"] and "latest" in bad_after.json()["detail"]


def test_no_estimate_and_no_reference_are_409_and_404(server):
    with client(server["url"]) as http:
        run = server["run"]
        for what in ("table", "render.png", "export", "export?format=gltf"):
            response = http.get(f"/runs/{run}/{what}")
            assert response.status_code == 409 and "no reconstructed table yet" in response.json()["detail"]
        response = http.get(f"/runs/{run}/comparison.png")
        assert response.status_code == 404 and "no reference" in response.json()["detail"]


def test_token_file_is_made_once_with_mode_0600(tmp_path, monkeypatch):
    monkeypatch.delenv("GONIO_TOKEN", raising=False)
    db = tmp_path / "fresh.sqlite"
    first = create_app(db)
    path = token_path(db)
    assert first.state.token_generated and first.state.token_source == str(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    token = path.read_text().strip()
    assert len(token) >= 40
    second = create_app(db)
    assert not second.state.token_generated and path.read_text().strip() == token
    monkeypatch.setenv("GONIO_TOKEN", "from-the-environment")
    third = create_app(db)
    assert third.state.token_source == "$GONIO_TOKEN"
