"""The API's bodies of the renderer exports: the format and model a client may ask for, and the provenance record.

Kept apart from :mod:`gonio.api.schemas` (the run, plan and device bodies)
because they mirror :mod:`gonio.export`: the formats are its registry's,
and the record is :func:`gonio.export.provenance.run_record`'s, documented
field by field in ``docs/export.md``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from ..export import FORMATS, MODELS
from .schemas import _Response

#: A format ``GET /runs/{id}/export`` writes (:data:`gonio.export.FORMATS`).
ExportFormatName = Literal[tuple(FORMATS)]
#: An analytic model of the fitted formats (:data:`gonio.export.MODELS`).
ExportModel = Literal[tuple(MODELS)]

FORMAT_DESCRIPTION = "the file format: " + "; ".join(f"{name}: {spec.what} ({spec.suffix})"
                                                     for name, spec in FORMATS.items())


class ProvenanceOut(_Response):
    """A table's provenance record (format ``gonio-provenance``): what the values are and where they came from."""

    format: Literal["gonio-provenance"]
    version: int
    created: str | None = None
    software: dict[str, Any] = Field(description="gonio's version and git commit, Python, numpy")
    quantity: dict[str, Any] = Field(description="BRDF f_r in 1/sr: not multiplied by cos(theta_i), not a "
                                                 "reflectance factor")
    channels: dict[str, Any]
    layout: dict[str, Any]
    source: dict[str, Any] = Field(description="the run: store, device, state, times, reference, readings")
    table: dict[str, Any] | None = Field(None, description="the table's valid cells and per-channel range (1/sr); "
                                                           "absent before the first estimate")
    white_reference: dict[str, Any] | None = None
    rig: dict[str, Any] | None = Field(None, description="the plan's rig file and its reach")
    plan: dict[str, Any] | None = None
    reconstruction: dict[str, Any] | None = Field(None, description="method, prior, the held-out error estimate; "
                                                                    "null before the first estimate")
    corrections: list[dict[str, Any]] | None = None
    uncertainty: dict[str, Any] | None = Field(None, description="the readings' standard deviations; null when "
                                                                 "none carries one")
    coverage: dict[str, Any] | None = None
    fit: dict[str, Any] | None = Field(None, description="the analytic fit of a fitted format")
    output: dict[str, Any] | None = Field(None, description="the exported file: format, name, bytes, sha256 "
                                                            "(with ?format=)")


__all__ = ["ExportFormatName", "ExportModel", "FORMAT_DESCRIPTION", "ProvenanceOut"]
