"""Run the service under uvicorn: ``gonio serve``.

:class:`Server` is uvicorn's server with three changes for a service that
holds long-lived event streams and a rig: the moment it is asked to stop
(SIGINT, SIGTERM or ``should_exit``), it tells the service, so the streams
end at once instead of holding the shutdown open; after a signal it
returns normally instead of re-raising the signal, so ``gonio serve`` exits
0 once its runs are left interrupted (resumable) and its simulators are
stopped; and the progress poll ``GET /runs/{id}`` is answered from memory
in front of FastAPI (:class:`ProgressPolls`), so that fifty dashboards
polling it cost the run threads little of the GIL they share.  The
listening socket is bound before the server starts, so ``--port 0`` serves
on a free port and the line printed names the real one.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import socket
import sys
import threading

import uvicorn

from ..acquisition.engine import favour_run_threads
from ..devices.affinity import leave_companion_cpu
from .app import create_app

#: Printed (and flushed) once the service accepts requests; tests and the bench wait for it.
LISTENING = "gonio serve: listening on "

#: The progress poll :class:`ProgressPolls` answers.
_RUN_PATH = re.compile(r"/runs/([1-9][0-9]{0,17})")


class ProgressPolls:
    """ASGI wrapper answering the progress poll ``GET /runs/{id}`` from the service's memory, before FastAPI.

    A dashboard or a script polls that one endpoint many times a second; its
    answer (:meth:`Service.cached_run_view <gonio.api.service.Service.cached_run_view>`)
    is already in memory, and the framework's routing, dependencies and response
    validation cost several times what making it does, in the thread and under the
    GIL that the run threads need.  The answer is the same JSON FastAPI sends;
    any other request, a query string, or a run whose view is not in memory yet goes
    on to the app.
    """

    def __init__(self, app):
        self.app = app

    @property
    def state(self):
        return self.app.state

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "GET" and not scope.get("query_string"):
            match = _RUN_PATH.fullmatch(scope["path"])
            service = getattr(self.app.state, "service", None)
            if match is not None and service is not None and service.store is not None:
                view = service.cached_run_view(int(match[1]))
                if view is not None:
                    body = json.dumps(view, allow_nan=False, separators=(",", ":")).encode()
                    await send({"type": "http.response.start", "status": 200,
                                "headers": [(b"content-length", str(len(body)).encode()),
                                            (b"content-type", b"application/json")]})
                    await send({"type": "http.response.body", "body": body})
                    return
        await self.app(scope, receive, send)


class Server(uvicorn.Server):
    """uvicorn's server that ends the service's event streams as soon as it is asked to stop."""

    def __init__(self, config, announce=None):
        if getattr(getattr(config.app, "state", None), "service", None) is not None:
            config.app = ProgressPolls(config.app)
        super().__init__(config)
        self.announce = announce

    async def startup(self, sockets=None):
        await super().startup(sockets=sockets)
        if self.started and self.announce is not None and not self.should_exit:
            self.announce()

    async def on_tick(self, counter):
        should_exit = await super().on_tick(counter)
        if should_exit:
            app = self.config.app
            service = getattr(getattr(app, "state", None), "service", None)
            if service is not None:
                service.begin_shutdown()
        return should_exit

    @contextlib.contextmanager
    def capture_signals(self):
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        handled = (signal.SIGINT, signal.SIGTERM)
        previous = {sig: signal.signal(sig, self.handle_exit) for sig in handled}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def bind(host, port):
    """A listening TCP socket on ``host:port`` (0: a free port), IPv6 when the host is one.

    ``IPPROTO_TCP`` is named explicitly: asyncio turns Nagle's algorithm off
    (``TCP_NODELAY``) only on sockets whose protocol says TCP, and with it on,
    every answer after the first on a keep-alive connection waited 40 ms for
    the client's delayed ACK between its header and body segments.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def url_of(sock):
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def serve(db_path, host="127.0.0.1", port=8000, token=None, log_level="warning", access_log=False, out=None,
          **app_options):
    """Serve the store at ``db_path`` until SIGINT or SIGTERM; prints the URL (and a new token) to ``out``."""
    out = sys.stdout if out is None else out
    from ..acquisition.store import Store

    Store(db_path).close()  # a file that is not a store fails here, before a token file is written beside it
    sock = bind(host, port)
    leave_companion_cpu()  # this thread and all it starts keep off the CPU the run threads share with simulators
    app = create_app(db_path, token=token, **app_options)
    if app.state.token_generated:
        token_file = app.state.token_source
        print(f"gonio serve: new token, saved in {token_file} (mode 0600; send it as 'Authorization: Bearer "
              f"TOKEN'): {open(token_file, encoding='utf-8').read().strip()}", file=out, flush=True)
    else:
        print(f"gonio serve: token from {app.state.token_source}", file=out, flush=True)
    try:
        app.state.service.open()
    except BaseException:
        sock.close()
        raise
    url = url_of(sock)

    def announce():
        print(f"{LISTENING}{url} (API documentation at {url}/docs)", file=out, flush=True)

    favour_run_threads()  # the run threads share the GIL with the event loop answering polls
    # httptools parses a request in C (about a third of h11's time per poll, under the same GIL as the run
    # thread); uvloop, where installed, is uvicorn's "auto" loop.
    config = uvicorn.Config(app, http="httptools", log_level=log_level, access_log=access_log, lifespan="on",
                            timeout_graceful_shutdown=10, timeout_keep_alive=30)
    server = Server(config, announce=announce)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    return 0


__all__ = ["LISTENING", "Server", "bind", "serve", "url_of"]
