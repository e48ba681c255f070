"""Helpers of the API tests: a real uvicorn server (in a thread or a ``gonio serve`` process) and a client.

Nothing is mocked: the server listens on a loopback port, the store is a
real SQLite file, devices are real simulator processes (launched by the
service) or ports nobody listens on.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import httpx
import uvicorn

from gonio.api.app import create_app
from gonio.api.server import LISTENING, Server, bind, url_of

TOKEN = "test-token-" + "x" * 20
TIMEOUT = 90.0


def client(base_url, token=TOKEN, timeout=60.0):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=base_url, headers=headers, timeout=timeout)


@contextmanager
def thread_server(db_path, **app_options):
    """``(base_url, app)`` of a uvicorn server in a thread of this process; stopped on exit."""
    app_options.setdefault("heartbeat_s", 0.5)
    app = create_app(db_path, token=app_options.pop("token", TOKEN), **app_options)
    sock = bind("127.0.0.1", 0)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on", timeout_graceful_shutdown=10)
    server = Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    try:
        yield url_of(sock), app
    finally:
        server.should_exit = True
        thread.join(60)
        sock.close()
        assert not thread.is_alive(), "the server did not shut down"


class ServeProcess:
    """``gonio serve --db DB --port 0`` in a child process, with the test token."""

    def __init__(self, db_path):
        env = dict(os.environ, GONIO_TOKEN=TOKEN)
        self.proc = subprocess.Popen([sys.executable, "-m", "gonio", "serve", "--db", str(db_path), "--port", "0"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        self.url = self._wait_for_url()

    def _wait_for_url(self, timeout=60.0):
        deadline = time.monotonic() + timeout
        lines = []
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.5)
            if ready:
                line = self.proc.stdout.readline()
                if not line:
                    break
                lines.append(line)
                if line.startswith(LISTENING):
                    return line[len(LISTENING):].split()[0]
            elif self.proc.poll() is not None:
                break
        self.proc.kill()
        raise RuntimeError(f"gonio serve did not start: {''.join(lines)}{self.proc.stderr.read()}")

    def stop(self, sig=None, timeout=30.0):
        """Send ``sig`` (default SIGTERM) and wait; the exit status."""
        if self.proc.poll() is None:
            if sig is None:
                self.proc.terminate()
            else:
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError("gonio serve did not stop in time") from None
        return self.proc.returncode


def wait_for_run(http, run_id, predicate, timeout=TIMEOUT, interval=0.05):
    """Poll ``GET /runs/{id}`` until ``predicate(run)``; the run."""
    deadline = time.monotonic() + timeout
    while True:
        run = http.get(f"/runs/{run_id}").json()
        if predicate(run):
            return run
        if time.monotonic() > deadline:
            raise AssertionError(f"run {run_id} timed out: {run}")
        time.sleep(interval)


def cut_plan(http, plan_id, n):
    """A new plan: the first ``n`` entries of plan ``plan_id`` (an edited plan file, posted back)."""
    data = http.get(f"/plans/{plan_id}/file").json()
    data["entries"] = data["entries"][:n]
    response = http.post("/plans", json={"file": data})
    assert response.status_code == 201, response.text
    return response.json()["id"]


def read_sse(response, stop):
    """Parse a ``text/event-stream`` by hand; yields ``{"id", "event", "data"}`` until ``stop(event)``."""
    event = {}
    for line in response.iter_lines():
        if line == "":
            if "data" in event or "id" in event:
                yield event
                if stop(event):
                    return
            event = {}
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "data":
            event["data"] = event["data"] + "\n" + value if "data" in event else value
        elif name in ("id", "event", "retry"):
            event[name] = value
