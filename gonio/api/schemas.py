"""The request and response bodies of the REST API (pydantic v2).

Requests forbid unknown fields, so a misspelt option (``"seeed": 3``) is a
422 naming it instead of a silent default, and take JSON types strictly
(``true`` is not a rate of 1, ``"5"`` not a seed; an integer is a number).  Every number is bounded here
(ids, seeds, exposures, a rig's steps and speeds, a block's shape), so a
value that would overflow SQLite or exhaust memory is a 422 naming the field
before the library sees it.  Checks that need nothing but the value (ranges,
a block shape, a device URL from the allow-list of
:mod:`gonio.devices.urls`, the form of a material) live here; checks that
need the service (a material table under its materials folder:
:func:`resolve_material`; a plan or device id that exists) happen when the
request is served.  Responses document the shape for OpenAPI; they allow
extra fields so the service can add figures without breaking clients.
"""

from __future__ import annotations

import os
import stat
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..acquisition.estimate import DEFAULT_EXPOSURE_MS
from ..acquisition.exposure import MAX_AUTO_EXPOSURE_MS, TARGET_RANGE
from ..devices import sensor as _sensor
from ..devices.base import AXES
from ..devices.urls import MAX_URL_LENGTH, check_device_url
from ..reconstruction import sensor_noise as _noise
from ..reconstruction.grid import GRID_SHAPE
from ..reconstruction.materials import BUILTIN
from ..reconstruction.merl import FILE_BYTES

#: Most readings or events one page may hold.
MAX_PAGE = 10_000
#: Largest id, seed or cursor (SQLite's integers are 64-bit).
MAX_INT = 2**63 - 1
#: Longest exposure of one reading, ms.
MAX_EXPOSURE_MS = 60_000.0
#: Longest material name or table path.
MAX_MATERIAL_LENGTH = 500
#: Environment variable naming the folder the API may read material tables from (``gonio serve --materials``).
MATERIALS_ENV = "GONIO_MATERIALS_DIR"


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)  # strict: true is not a rate of 1, "5" not a seed


class _Response(BaseModel):
    model_config = ConfigDict(extra="allow")


#: Deepest nesting and most values of a plan file sent as JSON (a plan at rate 1 has ~900,000 entries).
MAX_FILE_DEPTH = 10
MAX_FILE_VALUES = 20_000_000


def check_json_bounds(value, what="file", max_depth=MAX_FILE_DEPTH, max_values=MAX_FILE_VALUES):
    """``value`` if its nesting, its size and every integer are bounded (ValueError naming the place otherwise).

    Run on a JSON value before the library reads it, so an integer of 400
    digits or a list nested 10,000 deep is a 422 naming where it is, not an
    overflow or a recursion error.
    """
    count = 0
    stack = [(value, what, 0)]
    while stack:
        item, where, depth = stack.pop()
        count += 1
        if count > max_values:
            raise ValueError(f"{what} has more than {max_values:,} values")
        if isinstance(item, bool) or item is None or isinstance(item, (str, float)):
            continue
        if isinstance(item, int):
            if not -MAX_INT <= item <= MAX_INT:
                raise ValueError(f"{where} is an integer of {len(str(abs(item)))} digits; integers must lie "
                                 f"within +-{MAX_INT} (2**63 - 1)")
            continue
        if depth >= max_depth:
            raise ValueError(f"{where} is nested deeper than {max_depth} levels")
        if isinstance(item, dict):
            stack.extend((v, f"{where}.{k}", depth + 1) for k, v in item.items())
        elif isinstance(item, list):
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(item))
    return value


def shipped_name(value):
    """``DB/NAME`` of the shipped material ``value`` names, else None (no file is looked at; ambiguous: ValueError)."""
    from ..reconstruction.measured import resolve

    found = resolve(value)
    return None if found is None else "/".join(found)


def _named():
    return f"a built-in material ({', '.join(BUILTIN)}), a shipped one DB/NAME (merl/dark-red-paint: GET /materials)"


def check_material(value: str, what: str = "material") -> str:
    """The form of a material from a request: a built-in name, a shipped material (given as ``DB/NAME``), or a
    ``.binary`` table name (ValueError otherwise).

    Only the form: whether the table exists under the service's materials
    folder is :func:`resolve_material`'s check, when the request is served.
    """
    if value in BUILTIN:
        return value
    if "\0" in value or any(ord(ch) < 32 for ch in value):
        raise ValueError(f"{what} has control characters; give {_named()} "
                         "or NAME.binary, a table in the service's materials folder")
    shipped = shipped_name(value)
    if shipped is not None:
        return shipped
    if not value.endswith(".binary"):
        from ..reconstruction.measured import unknown_hint

        raise ValueError(f"{what} {value!r}{unknown_hint(value)} is neither {_named()} "
                         "nor NAME.binary, a MERL table in the service's materials folder")
    return value


def resolve_material(value, materials_dir, what="material") -> str:
    """A built-in or shipped name as it is (a shipped one as ``DB/NAME``), or the real path of a MERL table inside
    ``materials_dir``.

    ``value`` is a name relative to the folder (``gold.binary``,
    ``metals/gold.binary``) or an absolute path inside it; symlinks are
    followed and must stay inside.  Only ``stat`` is used: the file is a
    regular file of a MERL table's size, and nothing is opened or read here
    (a table that is malformed inside fails when it is read, naming what is
    wrong, never quoting it).  With no folder (``materials_dir`` None) only
    the built-in and shipped names are accepted.  A refusal is a
    :class:`~gonio.api.errors.ServiceError` (422) naming ``value``.
    """
    from .errors import ServiceError

    if value in BUILTIN:
        return value
    try:
        shipped = shipped_name(value)
    except ValueError as error:
        raise ServiceError(422, f"{what}: {error}") from None
    if shipped is not None:
        return shipped
    builtin = _named()
    if materials_dir is None:
        raise ServiceError(422, f"{what} {value!r}: this service reads no table files (gonio serve --materials "
                                f"DIR or ${MATERIALS_ENV} allows tables in DIR); give {builtin}")
    folder = os.path.realpath(materials_dir)
    try:
        path = os.path.realpath(os.path.join(folder, value))  # an absolute value replaces the folder
    except (OSError, ValueError):
        path = ""
    accepted = f"give {builtin} or NAME.binary, a table in the materials folder {folder}"
    if os.path.commonpath([folder, path or "/"]) != folder or path == folder:
        raise ServiceError(422, f"{what} {value!r} is not inside the materials folder; {accepted}")
    try:
        st = os.stat(path)
    except OSError:
        raise ServiceError(422, f"{what} {value!r} does not exist in the materials folder; {accepted}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ServiceError(422, f"{what} {value!r} is not a regular file; {accepted}")
    if st.st_size != FILE_BYTES:
        raise ServiceError(422, f"{what} {value!r} is {st.st_size:,} bytes, not a MERL table "
                                f"({FILE_BYTES:,} bytes); {accepted}")
    return path


# --------------------------------------------------------------------------- devices


class SimulatorSpec(_Request):
    """A simulated rig the service launches (``gonio sim``) and owns."""

    material: str = Field(min_length=1, max_length=MAX_MATERIAL_LENGTH,
                          description="a built-in material (" + ", ".join(BUILTIN) + "), a shipped measured "
                                      "material DB/NAME (merl/dark-red-paint: GET /materials lists them) or "
                                      "NAME.binary, a MERL "
                                      "table in the service's materials folder (gonio serve --materials DIR)")
    noise: bool = Field(True, description="shot and read noise on the readings (false: exact readings)")
    speed: float = Field(0.0, ge=0, le=1000, allow_inf_nan=False,
                         description="wall seconds per rig second: 0 instant (default), 1 real time")
    seed: int = Field(0, ge=0, le=MAX_INT, description="seed of the simulator's noise")

    @field_validator("material")
    @classmethod
    def _material(cls, value):
        return check_material(value)


class DeviceCreate(_Request):
    """Register a rig by its port URL, or a simulator the service launches: exactly one of the two."""

    url: str | None = Field(None, min_length=1, max_length=MAX_URL_LENGTH,
                            description="the rig's port: socket://HOST:PORT, rfc2217://HOST:PORT (port 1-65535, "
                                        "no options) or the path of a serial terminal device (/dev/ttyUSB0, "
                                        "/dev/serial/by-id/..., a pty /dev/pts/N)")
    simulator: SimulatorSpec | None = None

    @model_validator(mode="after")
    def _one_of(self):
        if (self.url is None) == (self.simulator is None):
            raise ValueError("give exactly one of 'url' (a rig's port) or 'simulator' (a simulated rig)")
        return self

    @field_validator("url")
    @classmethod
    def _url(cls, value):
        return None if value is None else check_device_url(value)  # stat only: nothing is opened


class DeviceOut(_Response):
    id: int
    kind: Literal["port", "simulator"]
    url: str | None = Field(description="the port the rig is reached at (a simulator's changes when relaunched)")
    status: str = Field(description="port: registered; simulator: starting, ready, failed or stopped")
    error: str | None = None
    simulator: dict | None = None
    busy_run: int | None = Field(None, description="the run using the device now, if any")
    pid: int | None = Field(None, description="a simulator's process id (null unless the request has the token)")
    created: float


# --------------------------------------------------------------------------- plans


class AxisIn(_Request):
    """One axis of a rig (degrees, seconds): as a table of the rig file."""

    min: float = Field(ge=-360, le=360, allow_inf_nan=False, description="travel limit, degrees")
    max: float = Field(ge=-360, le=360, allow_inf_nan=False, description="travel limit, degrees")
    speed: float = Field(ge=0.01, le=10_000, allow_inf_nan=False, description="cruise speed, degrees per second")
    accel: float = Field(ge=0.01, le=100_000, allow_inf_nan=False,
                         description="acceleration, degrees per second squared")


class SensorIn(_Request):
    """A rig's sensor noise figures (the rig file's ``[sensor]`` table; docs/sensor.md)."""

    read_noise: float = Field(_noise.DEFAULT_READ_NOISE, ge=_sensor.READ_NOISE_RANGE[0],
                              le=_sensor.READ_NOISE_RANGE[1], allow_inf_nan=False,
                              description="read noise, counts (sd)")
    electrons_per_count: float = Field(_noise.DEFAULT_ELECTRONS_PER_COUNT, ge=_sensor.ELECTRONS_PER_COUNT_RANGE[0],
                                       le=_sensor.ELECTRONS_PER_COUNT_RANGE[1], allow_inf_nan=False,
                                       description="electrons one count stands for at gain 1")


class RigIn(_Request):
    """A rig geometry as JSON (the rig file's tables: ``RigModel.as_dict()``), each number bounded.

    The bounds keep a request's cost sane (an ``azimuth_step`` under 1 degree
    multiplies the planner's search and memory); the library's checks
    (:mod:`gonio.devices.rig_file`) then apply: ``azimuth_step`` divides 180,
    ``min < max``, elevations within 0..90, ``home`` within the limits.
    """

    name: str | None = Field(None, max_length=200)
    settle_time: float = Field(ge=0, le=60, allow_inf_nan=False, description="seconds")
    min_arm_angle: float = Field(ge=0, lt=180, allow_inf_nan=False, description="degrees")
    azimuth_step: float = Field(ge=1, le=180, allow_inf_nan=False,
                                description="degrees, dividing 180 (1 to 180: finer costs the planner memory)")
    home: list[float] | None = Field(None, min_length=len(AXES), max_length=len(AXES),
                                     description="[" + ", ".join(AXES) + "], degrees")
    axes: dict[Literal[AXES], AxisIn] = Field(description="one table per axis: " + ", ".join(AXES))
    sensor: SensorIn | None = Field(None, description="the sensor's noise figures, for each reading's sigma "
                                                      "(default the simulator's sensor)")

    @field_validator("home")
    @classmethod
    def _home(cls, value):
        if value is not None and not all(-360 <= a <= 360 for a in value):
            raise ValueError("home angles must be finite degrees within -360..360")
        return value

    def as_rig_dict(self):
        """The dict :meth:`~gonio.devices.rig_model.RigModel.from_dict` reads."""
        return self.model_dump(exclude_none=True)


#: ``"auto"`` or a fixed exposure in ms (the exposure policy, :mod:`gonio.acquisition.exposure`).
ExposureIn = Literal["auto"] | Annotated[float, Field(gt=0, le=MAX_EXPOSURE_MS, allow_inf_nan=False)] | None
MaxExposureIn = Annotated[float | None, Field(gt=0, le=MAX_AUTO_EXPOSURE_MS, allow_inf_nan=False)]
TargetIn = Annotated[float | None, Field(ge=TARGET_RANGE[0], le=TARGET_RANGE[1], allow_inf_nan=False)]
EXPOSURE_HELP = ("'auto': each reading's exposure chosen so its brightest channel nears the target share of full "
                 "well, within the plan's time budget; or a fixed exposure in ms")
MAX_EXPOSURE_HELP = "with exposure 'auto': the longest exposure in ms (default 1000)"
TARGET_HELP = "with exposure 'auto': the share of full well aimed at (default 0.5)"


def _check_auto_fields(body):
    """``max_exposure_ms`` and ``exposure_target`` only with ``exposure`` ``"auto"``."""
    if body.exposure != "auto" and (body.max_exposure_ms is not None or body.exposure_target is not None):
        raise ValueError("max_exposure_ms and exposure_target go with exposure 'auto', not "
                         + ("no exposure" if body.exposure is None else f"exposure {body.exposure:g}"))
    if body.exposure is not None and body.exposure_ms is not None:
        raise ValueError("give 'exposure' or 'exposure_ms', not both")


class PlanCreate(_Request):
    """Make a plan (as ``gonio plan``) from a rate, or store a plan file (``file``, e.g. an edited one)."""

    rate: float | None = Field(None, gt=0, le=1, allow_inf_nan=False,
                               description="share of the valid cells to measure, in (0, 1]; e.g. 0.05")
    block: Annotated[list[int], Field(min_length=3, max_length=3)] | str = Field(
        [10, 10, 10], validate_default=True,
        description="block shape of the per-block draw: \"10x10x10\" or [10, 10, 10]; each side within "
                    + "x".join(f"1..{n}" for n in GRID_SHAPE))
    seed: int = Field(0, ge=0, le=MAX_INT, description="seed of the draw")
    rig: RigIn | None = Field(None, description="a rig geometry (RigModel.as_dict(), the TOML file's tables as "
                                                "JSON); default the reference rig")
    exposure_ms: float | None = Field(None, gt=0, le=MAX_EXPOSURE_MS, allow_inf_nan=False,
                                      description=f"a fixed exposure of every reading in ms (a plan without "
                                                  f"'exposure' either: auto, its lamp reference at "
                                                  f"{DEFAULT_EXPOSURE_MS:g} ms)")
    exposure: ExposureIn = Field(None, description=EXPOSURE_HELP)
    max_exposure_ms: MaxExposureIn = Field(None, description=MAX_EXPOSURE_HELP)
    exposure_target: TargetIn = Field(None, description=TARGET_HELP)
    note: str | None = Field(None, max_length=2000)
    file: dict[str, Any] | None = Field(None, description="a whole plan file (format gonio-plan, version 1) "
                                                          "instead of rate/block/seed/rig")

    @field_validator("block")
    @classmethod
    def _block(cls, value):
        from ..reconstruction.sampling import parse_block

        if isinstance(value, str):
            if len(value) > 40:
                raise ValueError(f"block {value[:40]!r}... is too long; give three integers like 10x10x10")
            value = parse_block(value)
        sides = "x".join(f"1..{n}" for n in GRID_SHAPE)
        if not all(1 <= b <= n for b, n in zip(value, GRID_SHAPE)):
            raise ValueError(f"block {list(value)} is not three integers within {sides}")
        return tuple(value)

    @field_validator("file")
    @classmethod
    def _file(cls, value):
        """Bounded as a request's own fields are (the store then checks the format, naming the field)."""
        if value is None:
            return None
        check_json_bounds(value)
        if isinstance(value.get("rig"), dict):
            try:
                RigIn.model_validate(value["rig"])
            except ValidationError as error:
                first = error.errors()[0]
                where = ".".join(str(part) for part in first["loc"])
                raise ValueError(f"file.rig.{where}: {first['msg']}") from None
        exposure = value.get("exposure_ms")
        if isinstance(exposure, (int, float)) and not isinstance(exposure, bool) and exposure > MAX_EXPOSURE_MS:
            raise ValueError(f"file.exposure_ms {exposure:g} is over {MAX_EXPOSURE_MS:g} ms")
        block = value.get("block")
        if (isinstance(block, list) and len(block) == len(GRID_SHAPE)
                and all(isinstance(b, int) and not isinstance(b, bool) for b in block)
                and not all(1 <= b <= n for b, n in zip(block, GRID_SHAPE))):
            raise ValueError(f"file.block {block} is not three integers within "
                             + "x".join(f"1..{n}" for n in GRID_SHAPE))
        return value

    @model_validator(mode="after")
    def _rate_or_file(self):
        if (self.rate is None) == (self.file is None):
            raise ValueError("give either 'rate' (make a plan) or 'file' (store a plan file), not both or neither")
        exposure_fields = {"exposure_ms", "exposure", "max_exposure_ms", "exposure_target"}
        if self.file is not None and self.model_fields_set & ({"block", "seed", "rig", "note"} | exposure_fields):
            raise ValueError("with 'file', the plan file says block, seed, rig and exposure; give none of them")
        _check_auto_fields(self)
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
    plan_id: int = Field(ge=1, le=MAX_INT)
    device_id: int = Field(ge=1, le=MAX_INT)
    reference: str | None = Field(None, min_length=1, max_length=MAX_MATERIAL_LENGTH,
                                  description="ground truth to score the final table against: a built-in "
                                              "or shipped measured material (merl/dark-red-paint) or NAME.binary "
                                              "in the service's materials folder")
    exposure_ms: float | None = Field(None, gt=0, le=MAX_EXPOSURE_MS, allow_inf_nan=False,
                                      description="a fixed exposure of a reading (default the plan's policy)")
    exposure: ExposureIn = Field(None, description=EXPOSURE_HELP + " (default the plan's)")
    max_exposure_ms: MaxExposureIn = Field(None, description=MAX_EXPOSURE_HELP)
    exposure_target: TargetIn = Field(None, description=TARGET_HELP)
    every: int | None = Field(None, ge=100, le=10**9, description="readings between two online reconstructions "
                                                                  "(default a fifth of the plan, at least 1000)")

    @field_validator("reference")
    @classmethod
    def _reference(cls, value):
        return None if value is None else check_material(value, "reference")

    @model_validator(mode="after")
    def _exposure(self):
        fixed = self.exposure_ms is not None or self.exposure not in (None, "auto")
        if fixed and (self.max_exposure_ms is not None or self.exposure_target is not None):
            raise ValueError("max_exposure_ms and exposure_target go with exposure 'auto' (or a plan's), "
                             "not a fixed exposure")
        if self.exposure is not None and self.exposure_ms is not None:
            raise ValueError("give 'exposure' or 'exposure_ms', not both")
        return self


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
                                              "estimate, final, estimated_render_psnr (the predicted Metric 1 of "
                                              "the final table, else of the latest version; no truth used), "
                                              "estimated_render_psnr_of, estimated_render_psnr_covers, "
                                              "estimated_render_psnr_regions (the final table's PSNR were only "
                                              "the measured, in-reach or out-of-reach cells in error)")
    metrics: dict | None = Field(description="the final table against the reference (EVALUATION.md)")


class ReadingsPage(_Response):
    run_id: int
    readings: list[dict] = Field(description="readings in id order, each: id, run_id, entry, cell, pose_deg [4] "
                                             "(degrees), counts [3] (raw), dark, full_well, exposure_ms, gain, "
                                             "flags, time, reflectance [3] (1/sr; null when saturated), sigma [3] "
                                             "(the reflectance's standard deviation; null when unknown, e.g. a "
                                             "reading stored before gonio kept it, or not calibrated)")
    next: int | None = Field(description="pass as ?after= for the next page; null when this page is the last "
                                         "one so far")


class EventsPage(_Response):
    events: list[dict]
    next: int | None


class ErrorOut(_Response):
    """Every error answer: ``detail`` says what was wrong and what is accepted.

    Some add fields: a 422 for a malformed request has pydantic's list
    (``errors``), a 409 for an action the state does not allow has ``state``,
    ``action`` and ``allowed``, a busy device ``busy_run``.
    """

    detail: str


__all__ = ["AbortRequest", "AxisIn", "DeviceCreate", "DeviceOut", "ErrorOut", "EventsPage", "MATERIALS_ENV",
           "MAX_EXPOSURE_MS", "MAX_INT", "MAX_PAGE", "PlanCreate", "PlanSummary", "Progress", "ReadingsPage",
           "RigIn", "RunCreate", "RunOut", "SensorIn", "SimulatorSpec", "check_json_bounds", "check_material",
           "resolve_material"]
