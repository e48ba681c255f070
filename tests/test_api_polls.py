"""The progress poll ``GET /runs/{id}`` that :class:`gonio.api.server.ProgressPolls` answers from memory.

A real uvicorn server in a thread (:class:`gonio.api.server.Server`, as
``gonio serve`` runs it): the answer from memory must be what FastAPI
itself answers (a query string sends the request on to FastAPI), and
what the fast path cannot answer must still get FastAPI's status and body.
"""

from __future__ import annotations

from api_support import client, thread_server


def test_the_poll_from_memory_is_what_fastapi_answers(tmp_path):
    with thread_server(tmp_path / "gonio.sqlite") as (url, _app):
        with client(url) as http:
            plan = http.post("/plans", json={"rate": 0.001}).json()
            device = http.post("/devices", json={"url": "socket://127.0.0.1:9"}).json()
            run_id = http.post("/runs", json={"plan_id": plan["id"], "device_id": device["id"]}).json()["id"]
            fast = http.get(f"/runs/{run_id}")
            framework = http.get(f"/runs/{run_id}", params={"via": "fastapi"})
            assert fast.status_code == framework.status_code == 200
            assert fast.headers["content-type"] == framework.headers["content-type"] == "application/json"
            assert fast.json() == framework.json()
            assert fast.json()["id"] == run_id and fast.json()["state"] == "created"
            for path, status in ((f"/runs/{run_id + 1}", 404), ("/runs/0", 422), ("/runs/x", 422)):
                answer = http.get(path)
                assert answer.status_code == status, (path, answer.text)
                assert isinstance(answer.json()["detail"], str)
