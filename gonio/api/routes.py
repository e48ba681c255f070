"""The endpoints: thin wrappers that validate, call :class:`gonio.api.service.Service` and shape the answer.

Blocking work (SQLite, planning, the engine's pause and abort, writing a
table, rendering) runs in a worker thread: plain ``def`` endpoints (FastAPI
runs them in its thread pool) or ``run_in_threadpool``.  The progress poll
``GET /runs/{id}`` is ``async`` and answers from memory when it can, so it
stays fast while the event loop's workers are busy.

Mutating routes carry the bearer scheme for OpenAPI; the token itself is
checked by :class:`gonio.api.auth.BearerTokenMiddleware` before the body is
read.  Every operation declares the error statuses it can answer
(:func:`gonio.api.deps.errors`), so the OpenAPI schema says what a client
gets back.  A material or reference naming a table is resolved inside the
service's materials folder (:func:`gonio.api.schemas.resolve_material`)
before anything else happens.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse
from starlette.background import BackgroundTask

from .. import __version__
from .dashboard import page, prefers_html
from .deps import (
    MUTATING,
    MUTATING_ERRORS,
    After,
    Authorized,
    DeviceId,
    Limit,
    MaterialsDir,
    PlanId,
    RunId,
    ServiceDep,
    errors,
)
from .errors import ServiceError
from .events import event_stream, parse_cursor
from .export_schemas import FORMAT_DESCRIPTION, ExportFormatName, ExportModel, ProvenanceOut
from .schemas import (
    AbortRequest,
    DeviceCreate,
    DeviceOut,
    EventsPage,
    PlanCreate,
    PlanSummary,
    ReadingsPage,
    RunCreate,
    RunOut,
    resolve_material,
)

router = APIRouter()


# --------------------------------------------------------------------------- service


@router.get("/", tags=["service"], summary="what this service is and where its documentation is "
                                          "(a browser asking for HTML gets the dashboard; the store's path "
                                          "only with the token)")
def index(request: Request, authorized: Authorized):
    if prefers_html(request):
        return page()
    about = {"service": "gonio", "version": __version__, "docs": "/docs", "openapi": "/openapi.json",
             "auth": "POST, PUT, PATCH and DELETE need 'Authorization: Bearer TOKEN'; GETs are open"}
    if authorized:
        about["store"] = str(request.app.state.service.db_path)
    return about


# --------------------------------------------------------------------------- devices


def _shown(device, authorized):
    """A device's view as a client may see it: a simulator's pid only to a token holder (else null)."""
    return device if authorized else {**device, "pid": None}


@router.get("/devices", tags=["devices"], response_model=list[DeviceOut],
            summary="the registered devices (simulators' pids only with the token)")
def list_devices(service: ServiceDep, authorized: Authorized):
    return [_shown(device, authorized) for device in service.list_devices()]


@router.post("/devices", tags=["devices"], status_code=201, response_model=DeviceOut, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS, 409),
            summary="register a rig by its port URL, or launch a simulator the service owns")
def add_device(body: DeviceCreate, service: ServiceDep, materials_dir: MaterialsDir):
    simulator = None
    if body.simulator is not None:
        simulator = body.simulator.model_dump()
        simulator["material"] = resolve_material(simulator["material"], materials_dir)
    return service.add_device(url=body.url, simulator=simulator)


@router.get("/devices/{device_id}", tags=["devices"], response_model=DeviceOut, responses=errors(404, 422))
def get_device(device_id: DeviceId, service: ServiceDep, authorized: Authorized):
    return _shown(service.get_device(device_id), authorized)


# --------------------------------------------------------------------------- plans


@router.get("/plans", tags=["plans"], response_model=list[PlanSummary])
def list_plans(service: ServiceDep):
    return service.list_plans()


@router.post("/plans", tags=["plans"], status_code=201, response_model=PlanSummary, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS), summary="plan a sparse run (as gonio plan) or store a plan file")
def create_plan(body: PlanCreate, service: ServiceDep):
    if body.file is not None:
        return service.create_plan(file=body.file)
    rig = body.rig.as_rig_dict() if body.rig is not None else None
    return service.create_plan(rate=body.rate, block=body.block, seed=body.seed, rig=rig,
                               exposure_ms=body.exposure_ms, note=body.note, exposure=body.exposure,
                               max_exposure_ms=body.max_exposure_ms, exposure_target=body.exposure_target)


@router.get("/plans/{plan_id}", tags=["plans"], responses=errors(404, 422),
            summary="a plan's summary; ?entries=true adds its entries")
def get_plan(plan_id: PlanId, service: ServiceDep,
             entries: Annotated[bool, Query(description="include the entries (large: ~50,000 at 5 %)")] = False):
    summary = dict(service.get_plan(plan_id))
    if entries:
        summary["entries"] = service.plan_entries(plan_id)
    return summary


@router.get("/plans/{plan_id}/entries", tags=["plans"], responses=errors(404, 422),
            summary="a plan's entries in measurement order")
def get_plan_entries(plan_id: PlanId, service: ServiceDep):
    return service.plan_entries(plan_id)


@router.get("/plans/{plan_id}/file", tags=["plans"], responses=errors(404, 422),
            summary="the plan file as stored (format gonio-plan): edit it and POST it back as {\"file\": ...}")
def get_plan_file(plan_id: PlanId, service: ServiceDep):
    return service.store.get_plan(plan_id)


# --------------------------------------------------------------------------- runs


@router.get("/runs", tags=["runs"], response_model=list[RunOut])
def list_runs(service: ServiceDep):
    return service.list_runs()


@router.post("/runs", tags=["runs"], status_code=201, response_model=RunOut, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS, 404),
            summary="a new run of a plan on a device (state created; POST /runs/{id}/start starts it)")
def create_run(body: RunCreate, service: ServiceDep, materials_dir: MaterialsDir):
    reference = None if body.reference is None else resolve_material(body.reference, materials_dir, "reference")
    return service.create_run(body.plan_id, body.device_id, reference=reference,
                              exposure_ms=body.exposure_ms, every=body.every,
                              exposure={key: getattr(body, key) for key in ("exposure", "max_exposure_ms",
                                                                             "exposure_target")})


@router.get("/runs/{run_id}", tags=["runs"], response_model=RunOut, responses=errors(404, 422),
            summary="a run with its progress, rate, ETA, held-out error estimate and reference metrics")
async def get_run(run_id: RunId, service: ServiceDep):
    view = service.cached_run_view(run_id)
    if view is None:
        view = await run_in_threadpool(service.run_view, run_id)
    return view


@router.post("/runs/{run_id}/start", tags=["runs"], response_model=RunOut, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS, 404, 409),
            summary="start a created run, or go on with a paused, failed or interrupted one")
def start_run(run_id: RunId, service: ServiceDep):
    return service.start_run(run_id)


@router.post("/runs/{run_id}/pause", tags=["runs"], response_model=RunOut, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS, 404, 409),
            summary="pause once the current entry is stored")
def pause_run(run_id: RunId, service: ServiceDep):
    return service.pause_run(run_id)


@router.post("/runs/{run_id}/resume", tags=["runs"], response_model=RunOut, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS, 404, 409),
            summary="go on at the first unmeasured entry")
def resume_run(run_id: RunId, service: ServiceDep):
    return service.resume_run(run_id)


@router.post("/runs/{run_id}/abort", tags=["runs"], response_model=RunOut, dependencies=MUTATING,
             responses=errors(*MUTATING_ERRORS, 404, 409),
            summary="stop for good (optional body {\"reason\": ...})")
def abort_run(run_id: RunId, service: ServiceDep, body: AbortRequest | None = None):
    return service.abort_run(run_id, reason=body.reason if body is not None else None)


# --------------------------------------------------------------------------- readings


@router.get("/runs/{run_id}/readings", tags=["readings"], response_model=ReadingsPage,
            responses=errors(404, 422),
            summary="readings by id, paged: ?after=CURSOR&limit=N")
def get_readings(run_id: RunId, service: ServiceDep, after: After = 0, limit: Limit = 1000):
    return service.readings_page(run_id, after, limit)


def _export(service, run_id, kind, media_type):
    path = service.export(run_id, kind)
    return FileResponse(path, media_type=media_type, filename=f"run-{run_id}-readings.{kind}",
                        background=BackgroundTask(path.unlink, missing_ok=True))


@router.get("/runs/{run_id}/readings.csv", tags=["readings"], response_class=FileResponse,
            responses=errors(404, 422),
            summary="every reading as CSV (the store's export)")
def readings_csv(run_id: RunId, service: ServiceDep):
    return _export(service, run_id, "csv", "text/csv")


@router.get("/runs/{run_id}/readings.npz", tags=["readings"], response_class=FileResponse,
            responses=errors(404, 422),
            summary="every reading as NumPy arrays (.npz)")
def readings_npz(run_id: RunId, service: ServiceDep):
    return _export(service, run_id, "npz", "application/octet-stream")


# --------------------------------------------------------------------------- events


def existing_run(run_id: RunId, service: ServiceDep) -> int:
    """404 before a stream starts (once streaming, the status line is gone)."""
    service.store.get_run(run_id)
    return run_id


def cursor(service: ServiceDep,
           after: Annotated[str | None, Query(description="stream events after this id, or 'latest': only what "
                                                           "happens from now on (a reconnect's Last-Event-ID "
                                                           "still wins); default Last-Event-ID, else 0")] = None,
           last_event_id: Annotated[str | None, Header(description="resume after this event id")] = None) -> int:
    try:
        return parse_cursor(after, last_event_id, service.store.last_event_id)  # ids are global
    except ValueError as error:
        raise ServiceError(422, str(error)) from None


@router.get("/runs/{run_id}/events", tags=["events"], response_model=EventsPage,
            responses=errors(404, 422),
            summary="a run's stored events, paged: ?after=CURSOR&limit=N")
def get_events(run_id: RunId, service: ServiceDep, after: After = 0, limit: Limit = 1000):
    service.store.get_run(run_id)
    return service.events_page(run_id, after, limit)


#: OpenAPI description of an event stream's answer.
SSE_RESPONSES = {200: {"content": {"text/event-stream": {}},
                       "description": "server-sent events: id, event (the kind), data (the stored event as "
                                      "JSON); progress events without id; ': heartbeat' comments"}}


def _stream(request, run_id, after):
    state = request.app.state
    return StreamingResponse(event_stream(state.service, state.hub, run_id, after, state.heartbeat_s),
                             media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/runs/{run_id}/events/stream", tags=["events"], response_class=StreamingResponse,
            responses={**SSE_RESPONSES, **errors(404, 422)},
            summary="a run's events as server-sent events (Last-Event-ID resumes)")
async def stream_run_events(request: Request, run_id: Annotated[int, Depends(existing_run)],
                            after: Annotated[int, Depends(cursor)]):
    return _stream(request, run_id, after)


@router.get("/events", tags=["events"], response_class=StreamingResponse,
            responses={**SSE_RESPONSES, **errors(422)},
            summary="every run's events as server-sent events (Last-Event-ID resumes)")
async def stream_events(request: Request, after: Annotated[int, Depends(cursor)]):
    return _stream(request, None, after)


# --------------------------------------------------------------------------- tables and renders


def _estimate_headers(info):
    return {"X-Gonio-Estimate-Version": "final" if info["final"] else str(info["version"]),
            "X-Gonio-Estimate-Readings": str(info["readings"]),
            "X-Gonio-Estimate-Final": "true" if info["final"] else "false",
            "Cache-Control": "no-store"}


@router.get("/runs/{run_id}/table", tags=["tables"], response_class=FileResponse,
            responses=errors(404, 409, 422),
            summary="the reconstructed MERL .binary: the current estimate while running, the final one after (its "
                    "provenance record: GET /runs/{id}/provenance)")
def get_table(run_id: RunId, service: ServiceDep):
    path, info = service.table_file(run_id)
    headers = {**_estimate_headers(info), "Link": f'</runs/{run_id}/provenance>; rel="describedby"'}  # its record
    return FileResponse(path, media_type="application/octet-stream", headers=headers,
                        filename=f"run-{run_id}{'' if info['final'] else '-estimate'}.binary")


@router.get("/runs/{run_id}/render.png", tags=["tables"], response_class=FileResponse,
            responses=errors(404, 409, 422),
            summary="the current estimate's three sphere renders")
def get_render(run_id: RunId, service: ServiceDep):
    path, info = service.render_file(run_id)
    return FileResponse(path, media_type="image/png", headers=_estimate_headers(info))


@router.get("/runs/{run_id}/comparison.png", tags=["tables"], response_class=FileResponse,
            responses=errors(404, 409, 422),
            summary="reference / estimate / error picture (runs with a reference)")
def get_comparison(run_id: RunId, service: ServiceDep):
    path, info = service.comparison_file(run_id)
    return FileResponse(path, media_type="image/png", headers=_estimate_headers(info))


# --------------------------------------------------------------------------- exports for renderers


FormatQuery = Annotated[ExportFormatName, Query(alias="format", description=FORMAT_DESCRIPTION)]
OptionalFormatQuery = Annotated[ExportFormatName | None, Query(alias="format", description=FORMAT_DESCRIPTION)]
ModelQuery = Annotated[ExportModel, Query(description="the analytic model of materialx, gltf and mitsuba-scene")]


@router.get("/runs/{run_id}/export", tags=["tables"], response_class=FileResponse,
            responses=errors(404, 409, 422, 501),
            summary="the latest table in a renderer's format (merl, mitsuba .bsdf, or a fitted materialx, gltf, "
                    "mitsuba-scene), its provenance record inside where the format has room; the record at "
                    "GET /runs/{id}/provenance?format=")
def export_run(run_id: RunId, service: ServiceDep, export_format: FormatQuery = "merl",
               model: ModelQuery = "principled"):
    from ..export import get_format

    spec = get_format(export_format)
    path, info = service.export_file(run_id, export_format, model)
    query = f"format={export_format}" + (f"&model={model}" if spec.fitted else "")
    headers = {**_estimate_headers(info), "Link": f'</runs/{run_id}/provenance?{query}>; rel="describedby"'}
    return FileResponse(path, media_type=spec.media_type, headers=headers,
                        filename=f"run-{run_id}{'' if info['final'] else '-estimate'}{spec.suffix}")


@router.get("/runs/{run_id}/provenance", tags=["tables"], response_model=ProvenanceOut,
            responses=errors(404, 409, 422, 501),
            summary="the provenance record of the run's latest table: BRDF in 1/sr, white reference, rig and reach, "
                    "plan, reconstruction, corrections, uncertainty, software; with ?format= the record of that "
                    "export (its file's size and sha256)")
def get_provenance(run_id: RunId, service: ServiceDep, export_format: OptionalFormatQuery = None,
                   model: ModelQuery = "principled"):
    return service.provenance(run_id, export_format, model)


__all__ = ["router"]
