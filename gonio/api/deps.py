"""The dependencies the API's routers share: the service, path and query parameters, the auth scheme.

As the FastAPI full-stack template's ``api/deps.py``: every router imports
these from here, so no router imports another::

    from .deps import MUTATING, RunId, ServiceDep

    @router.post("/runs/{run_id}/start", dependencies=MUTATING)
    def start_run(run_id: RunId, service: ServiceDep):
        return service.start_run(run_id)
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request

from .auth import bearer_scheme
from .schemas import MAX_PAGE
from .service import Service

#: Dependencies of a route that changes the service (documents the bearer token in OpenAPI).
MUTATING = [Depends(bearer_scheme)]

RunId = Annotated[int, Path(ge=1, description="a run id (GET /runs lists them)")]
PlanId = Annotated[int, Path(ge=1, description="a plan id (GET /plans lists them)")]
DeviceId = Annotated[int, Path(ge=1, description="a device id (GET /devices lists them)")]
After = Annotated[int, Query(ge=0, description="only items with an id greater than this (the cursor)")]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"items per page, 1..{MAX_PAGE}")]


async def service_of(request: Request) -> Service:
    """The app's :class:`~gonio.api.service.Service` (async: FastAPI runs a sync dependency in a worker thread)."""
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(service_of)]

__all__ = ["After", "DeviceId", "Limit", "MUTATING", "PlanId", "RunId", "ServiceDep", "service_of"]
