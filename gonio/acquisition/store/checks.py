"""The argument checks of the sample store: each returns the value as stored, or raises :class:`InvalidInput`.

Every :class:`~gonio.acquisition.store.Store` method checks its arguments
with these before it writes anything, so a bad value (a NaN count, a bool
where an id belongs, an options dict holding ``inf``) never reaches the
file.  The message names the argument::

    from gonio.acquisition.store import checks

    checks.finite(3, "dark")                        # 3.0
    checks.integer(True, "gain")                    # InvalidInput: gain must be an integer, got bool True
    checks.vector((1, 2), "counts", 3)              # InvalidInput: counts must be 3 numbers, got 2: [1, 2]
"""

from __future__ import annotations

import enum
import json
import math

import numpy as np

from .errors import InvalidInput

__all__ = ["finite", "integer", "json_text", "page", "reading_values", "row_id", "text", "vector"]


def finite(value, name, minimum=None, positive=False) -> float:
    """``value`` as a finite float (optionally ``> 0`` or ``>= minimum``); ints and numpy numbers are fine."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInput(f"{name} must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InvalidInput(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise InvalidInput(f"{name} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise InvalidInput(f"{name} must be >= {minimum:g}, got {value!r}")
    return value


def integer(value, name, minimum=None) -> int:
    """``value`` as an int that fits SQLite's INTEGER (optionally ``>= minimum``); bools are refused."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InvalidInput(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise InvalidInput(f"{name} must be an integer >= {minimum}, got {value}")
    if value > 2 ** 63 - 1:
        raise InvalidInput(f"{name} {value} is too large (at most 2**63 - 1)")
    return value


def vector(value, name, size) -> list[float]:
    """``value`` (any iterable) as a list of ``size`` finite floats."""
    try:
        items = list(value)
    except TypeError:
        raise InvalidInput(f"{name} must be {size} numbers, got {type(value).__name__} {value!r}") from None
    if len(items) != size:
        raise InvalidInput(f"{name} must be {size} numbers, got {len(items)}: {items!r}")
    return [finite(v, f"{name}[{i}]") for i, v in enumerate(items)]


def text(value, name, optional=False) -> str | None:
    """``value`` as a non-empty string (or None too, when ``optional``; then an empty string is fine)."""
    if value is None and optional:
        return None
    if not isinstance(value, str) or (not optional and not value.strip()):
        raise InvalidInput(f"{name} must be {'a string or None' if optional else 'a non-empty string'}, "
                           f"got {value!r}")
    return value


def json_text(value, name, require_object=False) -> str:
    """``value`` as JSON text (keys sorted, no NaN/inf); with ``require_object``, a dict only."""
    if require_object and not isinstance(value, dict):
        raise InvalidInput(f"{name} must be a JSON object (dict), got {type(value).__name__}")
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as error:
        raise InvalidInput(f"{name} must be JSON-serialisable without NaN/inf: {error}") from None


def page(after, limit) -> tuple[int, int]:
    """``(after, limit)`` of a paged query: an id >= 0 and 1..100000 rows."""
    after = integer(after, "after", minimum=0)
    limit = integer(limit, "limit", minimum=1)
    if limit > 100_000:
        raise InvalidInput(f"limit must be at most 100000, got {limit}")
    return after, limit


def row_id(value, name) -> int:
    """``value`` as a table row id (an integer >= 1)."""
    return integer(value, name, minimum=1)


def reading_values(entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain, flags, time,
                   reflectance=None, sigma=None) -> tuple:
    """The checked values of one reading (the arguments of :meth:`Store.add_reading` after the run id).

    Returned in the column order of the ``readings`` table from ``entry`` on
    (:data:`~gonio.acquisition.store.rows.READING_COLUMNS`): entry, cell,
    la, le, sa, se, r, g, b, dark, full_well, exposure_ms, gain, flags, time,
    reflectance_r, reflectance_g, reflectance_b (None when not calibrated),
    sigma_r, sigma_g, sigma_b (the reflectance's standard deviation, each
    finite and >= 0; None when unknown; only with a reflectance).  Whether
    the entry is in the run's plan is the store's to check.
    """
    entry = integer(entry, "entry", minimum=0)
    cell = integer(cell, "cell", minimum=0)
    pose = vector(pose_deg, "pose_deg", 4)
    rgb = vector(counts, "counts", 3)
    dark = finite(dark, "dark")
    full_well = finite(full_well, "full_well", positive=True)
    exposure_ms = finite(exposure_ms, "exposure_ms", positive=True)
    gain = integer(gain, "gain", minimum=1)
    flags = integer(int(flags) if isinstance(flags, enum.IntFlag) else flags, "flags", minimum=0)
    time = finite(time, "time")
    rho = [None, None, None] if reflectance is None else vector(reflectance, "reflectance", 3)
    if sigma is None:
        sd = [None, None, None]
    elif reflectance is None:
        raise InvalidInput("sigma is the standard deviation of the reflectance: give it only with a "
                           "reflectance (None for a reading that is not calibrated)")
    else:
        sd = vector(sigma, "sigma", 3)
        for i, v in enumerate(sd):
            if v < 0:
                raise InvalidInput(f"sigma[{i}] must be a standard deviation >= 0, got {v!r}")
    return (entry, cell, *pose, *rgb, dark, full_well, exposure_ms, gain, flags, time, *rho, *sd)
