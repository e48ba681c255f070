"""The request and response bodies of the REST API (pydantic v2).

Requests forbid unknown fields, so a misspelt option (``"seeed": 3``) is a
422 naming it instead of a silent default.  Checks that need nothing but the
value (ranges, a block shape, a material that is a built-in name or an
existing file) live here; checks that need the store (a plan or device id
that exists) live in :mod:`gonio.api.service`.  Responses document the shape
for OpenAPI; they allow extra fields so the service can add figures without
breaking clients.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..acquisition.estimate import DEFAULT_EXPOSURE_MS
from ..reconstruction.materials import BUILTIN, is_builtin

#: Most readings or events one page may hold.
MAX_PAGE = 10_000


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Response(BaseModel):
    model_config = ConfigDict(extra="allow")


def check_material(value: str, what: str = "material") -> str:
    """A built-in material name or the path of an existing MERL ``.binary`` file (ValueError otherwise)."""
    if is_builtin(value):
        return value
    path = Path(value).expanduser()
    if value.endswith(".binary") and path.is_file():
        return str(path)
    if value.endswith(".binary"):
        raise ValueError(f"{what} file {value!r} does not exist on the server")
    raise ValueError(f"{what} {value!r} is neither a built-in material ({', '.join(BUILTIN)}) "
                     "nor the path of a MERL .binary file on the server")


# --------------------------------------------------------------------------- devices


class SimulatorSpec(_Request):
    """A simulated rig the service launches (``gonio sim``) and owns."""

    material: str = Field(description="a built-in material (" + ", ".join(BUILTIN) + ") or the path of a MERL "
                                      ".binary table on the server")
    noise: bool = Field(True, description="shot and read noise on the readings (false: exact readings)")
    speed: float = Field(0.0, ge=0, allow_inf_nan=False,
                         description="wall seconds per rig second: 0 instant (default), 1 real time")
    seed: int = Field(0, ge=0, description="seed of the simulator's noise")

    @field_validator("material")
    @classmethod
    def _material(cls, value):
        return check_material(value)


class DeviceCreate(_Request):
    """Register a rig by its port URL, or a simulator the service launches: exactly one of the two."""

    url: str | None = Field(None, min_length=1, max_length=500,
                            description="any pyserial URL: socket://HOST:PORT, /dev/ttyUSB0, rfc2217://...")
    simulator: SimulatorSpec | None = None

    @model_validator(mode="after")
    def _one_of(self):
        if (self.url is None) == (self.simulator is None):
            raise ValueError("give exactly one of 'url' (a rig's port) or 'simulator' (a simulated rig)")
        return self

    @field_validator("url")
    @classmethod
    def _url(cls, value):
        if value is None:
            return value
        if value != value.strip() or any(ch in value for ch in "\r\n\t"):
            raise ValueError(f"url {value!r} has surrounding blanks or control characters")
        import serial

        try:
            serial.serial_for_url(value, do_not_open=True)
        except (ValueError, serial.SerialException) as error:
            raise ValueError(f"url {value!r} is not a port pyserial can open ({error}); accepted: "
                             "socket://HOST:PORT, /dev/ttyUSB0, rfc2217://HOST:PORT, ...") from None
        return value


class DeviceOut(_Response):
    id: int
    kind: Literal["port", "simulator"]
    url: str | None = Field(description="the port the rig is reached at (a simulator's changes when relaunched)")
    status: str = Field(description="port: registered; simulator: starting, ready, failed or stopped")
    error: str | None = None
    simulator: dict | None = None
    busy_run: int | None = Field(None, description="the run using the device now, if any")
    created: float


# --------------------------------------------------------------------------- plans


class PlanCreate(_Request):
    """Make a plan (as ``gonio plan``) from a rate, or store a plan file (``file``, e.g. an edited one)."""

    rate: float | None = Field(None, gt=0, le=1, allow_inf_nan=False,
                               description="share of the valid cells to measure, in (0, 1]; e.g. 0.05")
    block: tuple[int, int, int] | str = Field((10, 10, 10), validate_default=True,
                                              description="block shape of the per-block draw: "
                                                          "\"10x10x10\" or [10, 10, 10]")
    seed: int = Field(0, ge=0, description="seed of the draw")
    rig: dict[str, Any] | None = Field(None, description="a rig geometry (RigModel.as_dict(), the TOML file's "
                                                         "tables as JSON); default the reference rig")
    exposure_ms: float = Field(DEFAULT_EXPOSURE_MS, gt=0, allow_inf_nan=False)
    note: str | None = Field(None, max_length=2000)
    file: dict[str, Any] | None = Field(None, description="a whole plan file (format gonio-plan, version 1) "
                                                          "instead of rate/block/seed/rig")

    @field_validator("block")
    @classmethod
    def _block(cls, value):
        from ..reconstruction.sampling import parse_block

        if isinstance(value, str):
            return parse_block(value)
        if min(value) < 1:
            raise ValueError(f"block {list(value)} is not three integers >= 1")
        return tuple(value)

    @model_validator(mode="after")
    def _rate_or_file(self):
        if (self.rate is None) == (self.file is None):
            raise ValueError("give either 'rate' (make a plan) or 'file' (store a plan file), not both or neither")
        if self.file is not None and self.model_fields_set & {"block", "seed", "rig", "exposure_ms", "note"}:
            raise ValueError("with 'file', the plan file says block, seed, rig and exposure; give none of them")
        return self


class PlanSummary(_Response):
    id: int
    rate: float
    seed: int
    block: list[int]
    entries: int
    cells_planned: int
    cells_unreachable: int
    estimated_seconds: float
    estimated: str = Field(description="the estimated duration as a person reads it")
    full_grid_seconds: float
    full_grid: str
    travel_saved_seconds: float
    travel_saved_fraction: float
    counts: dict
    travel_saved: dict


# --------------------------------------------------------------------------- runs


class RunCreate(_Request):
    plan_id: int = Field(ge=1)
    device_id: int = Field(ge=1)
    reference: str | None = Field(None, description="ground truth to score the final table against: a built-in "
                                                    "material or a MERL .binary path on the server")
    exposure_ms: float | None = Field(None, gt=0, allow_inf_nan=False,
                                      description="exposure of a reading (default the plan's)")
    every: int | None = Field(None, ge=100, description="readings between two online reconstructions "
                                                        "(default a fifth of the plan, at least 1000)")

    @field_validator("reference")
    @classmethod
    def _reference(cls, value):
        return None if value is None else check_material(value, "reference")


class AbortRequest(_Request):
    reason: str | None = Field(None, min_length=1, max_length=500)


class Progress(_Response):
    done: int
    planned: int
    fraction: float
    readings_per_s: float | None
    eta_s: float | None


class RunOut(_Response):
    id: int
    plan_id: int
    device: str
    device_id: int | None
    state: str
    reason: str | None
    allowed: list[str] = Field(description="the actions the state allows (POST /runs/{id}/ACTION)")
    created: float
    started: float | None
    finished: float | None
    reference: str | None
    options: dict
    progress: Progress
    estimate: dict | None = Field(description="the latest online estimate: version, readings, held-out error "
                                              "estimate, final")
    metrics: dict | None = Field(description="the final table against the reference (EVALUATION.md)")


class ReadingsPage(_Response):
    run_id: int
    readings: list[dict]
    next: int | None = Field(description="pass as ?after= for the next page; null when this page is the last "
                                         "one so far")


class EventsPage(_Response):
    events: list[dict]
    next: int | None


__all__ = ["AbortRequest", "DeviceCreate", "DeviceOut", "EventsPage", "MAX_PAGE", "PlanCreate", "PlanSummary",
           "Progress", "ReadingsPage", "RunCreate", "RunOut", "SimulatorSpec", "check_material"]
