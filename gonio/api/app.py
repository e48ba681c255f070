"""The FastAPI application: :func:`create_app` wires the service, the auth, the routes and the error mapping.

Errors a client can cause never come back as a 500: each error type of the
store, the engine and the planner maps to a 4xx with a ``detail`` that names
what was wrong and what is accepted (:data:`ERROR_STATUS`); request
validation errors become one readable line naming the fields, with
pydantic's list beside it (``errors``).
"""

from __future__ import annotations

import asyncio
import logging
import os
from contextlib import asynccontextmanager

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from .. import __version__
from ..acquisition import run_errors
from ..acquisition import store as _store
from ..acquisition.plan_file import PlanError
from ..devices.rig_file import RigConfigError
from ..devices.urls import DeviceUrlError
from ..errors import GonioError
from ..reconstruction.merl import MerlFormatError
from .auth import BearerTokenMiddleware, resolve_token
from .dashboard import install as install_dashboard
from .errors import ServiceError
from .events import StreamHub
from .routes import router
from .schemas import MATERIALS_ENV
from .service import Service

log = logging.getLogger(__name__)

#: Status of each error type a request can raise (Starlette picks the handler of the most specific class).
ERROR_STATUS = (
    (run_errors.RunNotFound, 404),
    (_store.NotFound, 404),
    (run_errors.InvalidTransition, 409),
    (run_errors.DeviceBusy, 409),
    (_store.StateError, 409),
    (_store.DuplicateReading, 409),
    (_store.InvalidInput, 422),
    (PlanError, 422),
    (RigConfigError, 422),
    (MerlFormatError, 422),
    (DeviceUrlError, 422),
    (_store.StoreError, 503),  # a closed store: the service is shutting down
    (GonioError, 422),  # any other refusal of the library's is about the request's input
    (ValueError, 422),  # a library check that raised the builtin: the input, not the service
)

DESCRIPTION = """\
Plan sparse BRDF acquisitions, run them on a gonioreflectometer (a serial rig or a
simulator the service launches), follow them live and download the table that
compressive sensing reconstructs from them.

**Auth**: every POST (and any PUT, PATCH, DELETE) needs `Authorization: Bearer TOKEN`;
the token is `$GONIO_TOKEN`, else the file `DB.token` next to the store (created, mode
0600, and printed by `gonio serve` the first time). GETs are open: watching a run needs
no secret (the store's path and the simulators' pids are shown only with the token).
Missing token: 401; wrong token: 403.

**Materials** (a simulator's, a run's reference): a built-in name, a shipped measured
material `DB/NAME` (`merl/dark-red-paint`, or a bare name only one database has; `GET
/materials` lists them), or `NAME.binary`, a MERL table in the folder `gonio serve
--materials DIR` (or `$GONIO_MATERIALS_DIR`) names; without one, no table files.  **Device URLs**: `socket://HOST:PORT`,
`rfc2217://HOST:PORT` or the path of a serial terminal device; nothing else.

**Errors** are JSON `{"detail": "..."}`: 404 for an unknown id (named), 409 for an
action the run's state does not allow (the state and the allowed actions are named) or a
busy device, 422 for a body or parameter that is not accepted.
"""


def _validation_detail(errors):
    parts = []
    for error in errors:
        loc = [str(part) for part in error.get("loc", ())]
        if error.get("type") == "json_invalid":
            reason = (error.get("ctx") or {}).get("error", "")
            at = f" at character {loc[1]}" if len(loc) > 1 else ""
            parts.append(f"the body is not valid JSON{at}: {reason}".rstrip(": "))
            continue
        where = ".".join(loc[1:] if loc and loc[0] == "body" and len(loc) > 1 else loc) or "request"
        message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{where}: {message}")
    return "; ".join(parts) or "invalid request"


def _plain_errors(errors):
    return [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": e.get("type")}
            for e in errors]


def _error_response(status, detail, **extra):
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    return JSONResponse({"detail": detail, **extra}, status_code=status, headers=headers)


def create_app(db_path, token=None, *, heartbeat_s=15.0, every=None, simulator_args=(), rig=None,
               materials_dir=None, prior=None) -> FastAPI:
    """The gonio service's ASGI app over the store at ``db_path``.

    ``token``: the bearer token of mutating requests (default
    :func:`gonio.api.auth.resolve_token`: ``$GONIO_TOKEN`` or ``DB.token``).
    ``heartbeat_s``: seconds between heartbeats of an idle event stream.
    ``every``, ``simulator_args``, ``rig``, ``prior``: see :class:`gonio.api.service.Service`.
    ``materials_dir``: the folder whose MERL tables requests may name
    (default ``$GONIO_MATERIALS_DIR``; unset: built-in and shipped materials only).
    The store is opened (and runs left running marked interrupted) when the
    app starts, and everything is stopped when it shuts down.
    """
    token, token_source, generated = resolve_token(db_path, token)
    service = Service(db_path, rig=rig, every=every, simulator_args=simulator_args, prior=prior)

    @asynccontextmanager
    async def lifespan(app):
        if service.store is None:  # gonio serve opens it first, to report a bad store as a usage error
            await anyio.to_thread.run_sync(service.open)
        app.state.hub = StreamHub(asyncio.get_running_loop())
        service.add_waker(app.state.hub.wake_threadsafe)
        try:
            yield
        finally:
            service.begin_shutdown()
            await anyio.to_thread.run_sync(service.close)

    app = FastAPI(title="gonio", version=__version__, description=DESCRIPTION, lifespan=lifespan)
    app.state.service = service
    app.state.heartbeat_s = float(heartbeat_s)
    app.state.token_source = token_source
    app.state.token_generated = generated
    if materials_dir is None:
        materials_dir = os.environ.get(MATERIALS_ENV) or None
    app.state.materials_dir = None if materials_dir is None else os.path.realpath(os.fspath(materials_dir))
    app.add_middleware(BearerTokenMiddleware, token=token)
    app.include_router(router)
    install_dashboard(app)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, error: ServiceError):
        return _error_response(error.status, str(error), **error.extra)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, error: StarletteHTTPException):
        if error.status_code == 400 and error.detail == "There was an error parsing the body":
            return _error_response(422, "the body cannot be read as JSON (not UTF-8 text, or nested too deeply); "
                                        "send JSON with 'Content-Type: application/json'")
        response = _error_response(error.status_code, str(error.detail))
        response.headers.update(error.headers or {})  # e.g. Allow on a 405
        return response

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, error: RequestValidationError):
        errors = error.errors()
        detail = _validation_detail(errors)
        content_type = request.headers.get("content-type", "")
        if "json" not in content_type and any(tuple(e.get("loc", ())) == ("body",) for e in errors):
            detail += (f" (the body was sent as {content_type or 'no content type'!r}; send JSON with "
                       "'Content-Type: application/json')")
        return _error_response(422, detail, errors=_plain_errors(errors))

    @app.exception_handler(run_errors.InvalidTransition)
    async def invalid_transition(request: Request, error: run_errors.InvalidTransition):
        return _error_response(409, str(error), state=error.state, action=error.action,
                               allowed=list(error.allowed))

    @app.exception_handler(run_errors.DeviceBusy)
    async def device_busy(request: Request, error: run_errors.DeviceBusy):
        return _error_response(409, str(error), busy_run=error.busy_run)

    def mapped(status):
        async def handler(request: Request, error: Exception):
            return _error_response(status, str(error))
        return handler

    for error_type, status in ERROR_STATUS:
        if error_type not in (run_errors.InvalidTransition, run_errors.DeviceBusy):
            app.add_exception_handler(error_type, mapped(status))
    return app


__all__ = ["ERROR_STATUS", "create_app"]
