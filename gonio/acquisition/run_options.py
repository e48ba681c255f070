"""The options a run may carry (its ``options`` object in the store), and their check.

A run's ``options`` override the engine's defaults for that run; the store
checks them when the run is created (:meth:`Store.create_run
<gonio.acquisition.store.Store.create_run>`), the engine again when it
starts the run (a run stored before the check, or written by hand, fails
with the reason instead of being left running)::

    check_run_options({"exposure_ms": 50.0, "reference_every": 200})   # the options, checked
    check_run_options({"reference_every": "often"})                      # RunOptionError naming it

The exposure policy's options ``exposure`` (``"auto"`` or ms),
``max_exposure_ms`` and ``exposure_target`` are checked by
:mod:`gonio.acquisition.exposure`.  Options not listed are kept and left alone.
"""

from __future__ import annotations

import math

from ..errors import GonioError
from .exposure import ExposureError, check_max_exposure, check_target, parse_exposure

__all__ = ["MAX_COUNT", "MAX_SATURATION_RETRIES", "RUN_OPTIONS", "RunOptionError", "check_run_options"]

#: Most readings an option counting readings may say (``reference_every``, ``every``).
MAX_COUNT = 10**9
#: Most saturation retries: each takes a quarter of the exposure before, so 30 reach below 1e-18 of it.
MAX_SATURATION_RETRIES = 30
#: Longest exposure a run may ask for, in milliseconds (an hour).
MAX_EXPOSURE_MS = 3_600_000.0

#: ``{name: (kind, lowest, highest, what it is)}`` of the options the engine and the service read.
RUN_OPTIONS = {
    "exposure_ms": ("number", 0.0, MAX_EXPOSURE_MS, "the exposure of a reading in milliseconds"),
    "reference_every": ("integer", 0, MAX_COUNT, "readings between two lamp references, 0 for never"),
    "saturation_retries": ("integer", 0, MAX_SATURATION_RETRIES, "retries of a saturated reading"),
    "every": ("integer", 1, MAX_COUNT, "readings between two online reconstructions"),
}


class RunOptionError(GonioError, ValueError):
    """A run option that is not what the engine can use; the message names it and what is accepted."""


def _check(name, value):
    kind, lowest, highest, what = RUN_OPTIONS[name]
    if kind == "number":
        accepted = f"a number > {lowest:,.0f} and <= {highest:,.0f} ({what})"
    else:
        accepted = f"an integer from {lowest:,} to {highest:,} ({what})"
    if isinstance(value, int) and value.bit_length() > 64:
        text = f"(an integer of about {int(value.bit_length() * math.log10(2)) + 1:,} digits)"
    else:
        text = repr(value) if len(repr(value)) <= 40 else repr(value)[:40] + "..."
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        problem = "is not a number"
    elif isinstance(value, float) and not math.isfinite(value):
        problem = "is not finite"
    elif kind == "integer" and value != int(value):
        problem = "is not a whole number"
    elif (value <= lowest if kind == "number" else value < lowest) or value > highest:
        problem = "is out of range"
    else:
        return
    raise RunOptionError(f"run option {name} {text} {problem}; accepted: {accepted}")


def check_run_options(options):
    """``options`` (a dict, or None for none) once every option in :data:`RUN_OPTIONS` is usable.

    Raises :class:`RunOptionError` naming the first option that is not.
    """
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise RunOptionError(f"run options must be an object of name: value, not {type(options).__name__}")
    for name in RUN_OPTIONS:
        if name in options and options[name] is not None:
            _check(name, options[name])
    checks = (("exposure", parse_exposure), ("max_exposure_ms", check_max_exposure), ("exposure_target", check_target))
    for name, check in checks:
        if options.get(name) is not None:
            try:
                check(options[name], f"run option {name}")
            except ExposureError as error:
                raise RunOptionError(str(error)) from None
    return options
