"""The dependencies the API's routers share: the service, path and query parameters, the auth scheme.

As the FastAPI full-stack template's ``api/deps.py``: every router imports
these from here, so no router imports another.  :func:`errors` gives the
``responses=`` of an operation: the error statuses it can answer, each
documented with the body every error has (``{"detail": "..."}``,
:class:`~gonio.api.schemas.ErrorOut`)::

    from .deps import MUTATING, RunId, ServiceDep, errors

    @router.post("/runs/{run_id}/start", dependencies=MUTATING, responses=errors(401, 403, 404, 409, 422))
    def start_run(run_id: RunId, service: ServiceDep):
        return service.start_run(run_id)
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request

from .auth import bearer_scheme, is_authorized
from .schemas import MAX_INT, MAX_PAGE, ErrorOut
from .service import Service

#: Dependencies of a route that changes the service (documents the bearer token in OpenAPI).
MUTATING = [Depends(bearer_scheme)]

RunId = Annotated[int, Path(ge=1, le=MAX_INT, description="a run id (GET /runs lists them)")]
PlanId = Annotated[int, Path(ge=1, le=MAX_INT, description="a plan id (GET /plans lists them)")]
DeviceId = Annotated[int, Path(ge=1, le=MAX_INT, description="a device id (GET /devices lists them)")]
After = Annotated[int, Query(ge=0, le=MAX_INT, description="only items with an id greater than this (the cursor)")]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"items per page, 1..{MAX_PAGE}")]

#: What each error status means, for OpenAPI.
ERROR_DESCRIPTIONS = {
    401: "no token: send 'Authorization: Bearer TOKEN'",
    403: "a token that is not this service's",
    404: "an unknown id (named in detail)",
    409: "an action the run's state does not allow (state, action, allowed), a busy device (busy_run), or no "
         "table yet",
    422: "a body or parameter that is not accepted (detail names the field and what is accepted; errors has "
         "pydantic's list)",
    501: "a format whose writer this gonio does not have (detail names it)",
}


def errors(*statuses) -> dict:
    """The ``responses=`` of an operation that can answer ``statuses``, each with the :class:`ErrorOut` body."""
    return {status: {"model": ErrorOut, "description": ERROR_DESCRIPTIONS[status]} for status in statuses}


#: The errors of a mutating operation besides its own: the token's and the body's.
MUTATING_ERRORS = (401, 403, 422)


async def service_of(request: Request) -> Service:
    """The app's :class:`~gonio.api.service.Service` (async: FastAPI runs a sync dependency in a worker thread)."""
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(service_of)]


def materials_dir_of(request: Request):
    """The folder the API may read material tables from (None: built-in and shipped materials only)."""
    return request.app.state.materials_dir


MaterialsDir = Annotated[object, Depends(materials_dir_of)]
#: Whether the request carries this service's token (a GET may; it then sees pids and the store's path).
Authorized = Annotated[bool, Depends(is_authorized)]

__all__ = ["After", "Authorized", "DeviceId", "ERROR_DESCRIPTIONS", "Limit", "MUTATING", "MUTATING_ERRORS",
           "MaterialsDir", "PlanId", "RunId", "ServiceDep", "errors", "materials_dir_of", "service_of"]
