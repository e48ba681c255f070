"""The web dashboard: its static files, and the read-only endpoints only it needs.

``gonio serve`` answers ``GET /`` with the dashboard (``static/index.html``)
when a browser asks for HTML, and with the JSON description of the service
otherwise (:func:`prefers_html`), so ``curl URL/`` keeps working.  The page
is plain HTML, CSS and ES modules under ``/static`` -- no build step and
nothing fetched from elsewhere, because labs run the service offline.

Three small GET endpoints serve what the existing API does not say in one
answer (:func:`install` adds them and the static files to the app):

* ``GET /materials``: the materials a simulator device can replay, built-in
  then shipped (``merl/dark-red-paint``), for the new-run form.
* ``GET /runs/{id}/history``: the held-out error estimate of every online
  estimate version, from the run's stored ``estimate`` events (so it
  survives a restart of the service), and the final reconstruction's record.
* ``GET /runs/{id}/coverage``: where in the (theta_h, theta_d) plane the
  run's readings have landed -- 90 x 90 counts summed over phi_d -- beside
  the counts its plan asks for, the valid cells, and the valid cells the
  plan's rig cannot reach.  The rig's reachability takes about three
  seconds to compute, so no request waits for it: the first one starts it
  in a thread and answers ``"reach": "pending"`` (``valid`` and
  ``unreachable`` null) until it is done, and it is kept per rig.  A plan's
  counts are kept per plan, a run's measured counts per number of readings
  (a poll while nothing was measured costs one ``COUNT``).  These are plain
  ``def`` routes, so FastAPI runs them in its worker threads, off the event
  loop.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from ..acquisition.states import EventKind
from ..jsonable import jsonable
from ..reconstruction.grid import GRID_SHAPE
from .deps import RunId, ServiceDep, errors

log = logging.getLogger(__name__)
#: The dashboard's files, shipped in the package (pyproject.toml's package-data).
STATIC_DIR = Path(__file__).with_name("static")
#: Bins of the coverage histogram: (theta_h, theta_d) of the MERL grid.
PLANE = GRID_SHAPE[:2]
#: Events read at once while collecting a run's history.
EVENTS_PAGE = 5000

#: Browsers revalidate (a 304 when unchanged) instead of guessing a freshness from the file's age, so an
#: upgraded gonio never runs last version's scripts.
NO_CACHE = {"Cache-Control": "no-cache"}


def prefers_html(request: Request) -> bool:
    """True when the client asks for an HTML page (a browser), not for JSON (curl, httpx, fetch)."""
    return "text/html" in request.headers.get("accept", "")


def page() -> FileResponse:
    """The dashboard's page."""
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers=NO_CACHE)


class _StaticFiles(StaticFiles):
    """Starlette's static files, with :data:`NO_CACHE`."""

    async def get_response(self, path, scope):
        response = await super().get_response(path, scope)
        response.headers.update(NO_CACHE)
        return response


def _plane_counts(cells) -> np.ndarray:
    """``(90, 90)`` counts of flat MERL cell indices by (theta_h, theta_d), summed over phi_d."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1)
    per_bin = GRID_SHAPE[2]
    return np.bincount(cells // per_bin, minlength=PLANE[0] * PLANE[1]).reshape(PLANE)


class Coverage:
    """The coverage histograms of a service's runs, cached (module docstring)."""

    def __init__(self, service):
        self.service = service
        self._lock = threading.Lock()
        self._rigs: dict[str, dict] = {}
        self._computing: set[str] = set()
        self._plans: dict[int, dict] = {}
        self._runs: dict[int, tuple] = {}

    def _rig_counts(self, rig_dict):
        """``valid`` and ``unreachable`` counts per bin for the rig of a plan, or None while being computed."""
        key = json.dumps(rig_dict, sort_keys=True)
        with self._lock:
            cached = self._rigs.get(key)
            if cached is None and key not in self._computing:
                self._computing.add(key)
                threading.Thread(target=self._compute_rig, args=(key, rig_dict), name="gonio-coverage-rig",
                                 daemon=True).start()
        return cached

    def _compute_rig(self, key, rig_dict):
        from ..devices.rig_model import RigModel
        from ..reconstruction.geometry import geometric_valid_mask

        counts = None
        try:
            default = self.service.rig
            # plans made by this service name its rig: reuse that model, whose reachability is then kept
            rig = default if rig_dict == default.as_dict() else RigModel.from_dict(rig_dict, source="the plan's rig")
            valid = geometric_valid_mask()
            unreachable = valid & ~rig.reachable_mask()
            counts = {"valid": valid.sum(axis=2), "unreachable": unreachable.sum(axis=2)}
        except Exception as error:  # the plan's rig was checked when it was stored: a bug, said in the answer
            log.exception("could not compute the reach of a plan's rig")
            counts = {"error": f"{type(error).__name__}: {error}"}
        finally:
            with self._lock:
                if counts is not None:
                    self._rigs[key] = counts
                self._computing.discard(key)

    def _plan(self, plan_id):
        """``entries`` (entry ids, sorted), their ``cells``, ``planned`` counts and the ``rig`` of a plan."""
        with self._lock:
            cached = self._plans.get(plan_id)
        if cached is not None:
            return cached
        data = self.service.store.get_plan(plan_id)
        entries = np.array([int(e["entry"]) for e in data["entries"]], dtype=np.int64)
        cells = np.array([int(e["cell"]) for e in data["entries"]], dtype=np.int64)
        order = np.argsort(entries, kind="stable")
        plan = {"entries": entries[order], "cells": cells[order], "planned": _plane_counts(cells),
                "rig": data["rig"]}
        with self._lock:
            self._plans[plan_id] = plan
        return plan

    def _measured(self, run_id, plan):
        """``(readings, counts)`` of the run's measured cells, recomputed only when the readings changed."""
        store = self.service.store
        readings = store.reading_count(run_id)
        with self._lock:
            cached = self._runs.get(run_id)
        if cached is not None and cached[0] == readings:
            return cached
        measured = np.fromiter(store.measured_entries(run_id), dtype=np.int64)
        at = np.clip(np.searchsorted(plan["entries"], measured), 0, max(plan["entries"].size - 1, 0))
        known = plan["entries"][at] == measured if plan["entries"].size else np.zeros(0, dtype=bool)
        result = (readings, _plane_counts(plan["cells"][at[known]]))
        with self._lock:
            self._runs[run_id] = result
        return result

    def of(self, run_id):
        """The ``GET /runs/{id}/coverage`` answer."""
        run = self.service.store.get_run(run_id)  # NotFound -> 404
        plan = self._plan(run["plan_id"])
        rig = self._rig_counts(plan["rig"])
        readings, measured = self._measured(run_id, plan)
        reach = "pending" if rig is None else "failed" if "error" in rig else "ready"
        ready = reach == "ready"
        return {
            "run_id": run_id, "plan_id": run["plan_id"], "readings": readings,
            "shape": list(PLANE), "axes": ["theta_h", "theta_d"],
            "theta_h_deg": "bin i is theta_h = 90 * (i / 90) ** 2 degrees (the MERL grid's square-root spacing)",
            "theta_d_deg": "bin j is theta_d = j degrees",
            "measured_cells": int(measured.sum()), "planned_cells": int(plan["planned"].sum()),
            "measured": measured.tolist(), "planned": plan["planned"].tolist(),
            "reach": reach, "reach_error": rig.get("error") if reach == "failed" else None,
            "unreachable_cells": int(rig["unreachable"].sum()) if ready else None,
            "valid": rig["valid"].tolist() if ready else None,
            "unreachable": rig["unreachable"].tolist() if ready else None,
        }


def history(service, run_id):
    """The ``GET /runs/{id}/history`` answer: every estimate version's record, and the final one's."""
    service.store.get_run(run_id)  # NotFound -> 404
    estimates, final, after = [], None, 0
    while True:
        events = service.store.events(run_id, after=after, limit=EVENTS_PAGE)
        for event in events:
            data = event["data"] if isinstance(event["data"], dict) else {}
            if event["kind"] == EventKind.ESTIMATE:
                estimates.append({"event_id": event["id"], **data, "time": data.get("time", event["time"])})
            elif event["kind"] == EventKind.RECONSTRUCTION:
                final = {"event_id": event["id"], "time": event["time"], **data}
        if len(events) < EVENTS_PAGE:
            break
        after = events[-1]["id"]
    return jsonable({"run_id": run_id, "estimates": estimates, "final": final})


router = APIRouter()


def coverage_of(request: Request) -> Coverage:
    return request.app.state.coverage


@router.get("/materials", tags=["devices"],
            summary="the materials a simulator device can replay: the built-in ones, then the shipped measured "
                    "ones as DB/NAME")
def list_materials():
    from ..reconstruction.materials import BUILTIN
    from ..reconstruction.measured import describe

    return {"materials": list(BUILTIN) + [record["qualified"] for record in describe()]}


@router.get("/runs/{run_id}/history", tags=["runs"],
            responses=errors(404, 422),
            summary="the held-out error estimate of every online estimate version, and the final table's record")
def get_history(run_id: RunId, service: ServiceDep):
    return history(service, run_id)


@router.get("/runs/{run_id}/coverage", tags=["runs"],
            responses=errors(404, 422),
            summary="90 x 90 counts by (theta_h, theta_d) of measured, planned, valid and unreachable cells "
                    "(valid and unreachable null while \"reach\" is \"pending\": ask again in a few seconds)")
def get_coverage(run_id: RunId, coverage: Annotated[Coverage, Depends(coverage_of)]):
    return coverage.of(run_id)


def install(app):
    """Add the dashboard's endpoints and static files to the service's app."""
    app.state.coverage = Coverage(app.state.service)
    app.include_router(router)
    app.mount("/static", _StaticFiles(directory=STATIC_DIR), name="static")


__all__ = ["Coverage", "STATIC_DIR", "history", "install", "page", "prefers_html", "router"]
