"""The argument checks of :func:`~gonio.bluesky.plans.brdf_scan` and :func:`~gonio.bluesky.plans.brdf_fly`.

Both plans check what they are given when they are called, before a
RunEngine runs them, and refuse it with a :class:`ScanError` that names
the argument and what is accepted.  This module needs neither bluesky nor
ophyd-async.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from ..acquisition.plan import Plan
from ..devices.base import AXES
from ..devices.rig_model import RigModel
from ..devices.sensor import SensorModel
from ..errors import GonioError

__all__ = ["DETECTOR_READINGS", "DETECTOR_SIGNALS", "ScanError", "as_plan", "check_detector", "check_options",
           "four_axes", "plan_sensor", "positive_int"]

#: The detector's signals the plan sets, and those its reading must hold.
DETECTOR_SIGNALS = ("exposure_ms", "mode")
DETECTOR_READINGS = ("counts_r", "counts_g", "counts_b", "dark", "full_well", "gain", "saturated")


class ScanError(GonioError, ValueError):
    """A scan's argument that cannot be used; the message names it and what is accepted."""


def as_plan(plan):
    """A :class:`Plan` from a Plan, a plan file's path or its dict."""
    if isinstance(plan, Plan):
        return plan
    if isinstance(plan, (str, Path)):
        return Plan.load(plan)
    if isinstance(plan, Mapping):
        return Plan.from_dict(dict(plan), source="given to brdf_scan")
    raise ScanError(f"plan {type(plan).__name__} is not a gonio plan; give a Plan, a plan file's path or its dict")


def four_axes(axes):
    """The four axes in :data:`~gonio.devices.base.AXES` order from a mapping, an object or a sequence."""
    if isinstance(axes, Mapping):
        missing = [name for name in AXES if name not in axes]
        if missing:
            raise ScanError(f"axes: no {', '.join(missing)}; give the four axes {', '.join(AXES)}")
        found = [axes[name] for name in AXES]
    elif isinstance(axes, Sequence) and not isinstance(axes, str):
        if len(axes) != 4:
            raise ScanError(f"axes: {len(axes)} given; give the four axes in the order {', '.join(AXES)}")
        found = list(axes)
    else:
        missing = [name for name in AXES if not hasattr(axes, name)]
        if missing:
            raise ScanError(f"axes {type(axes).__name__} has no {', '.join(missing)}; give the four axes "
                            f"{', '.join(AXES)} as a mapping, an object with those attributes or a sequence")
        found = [getattr(axes, name) for name in AXES]
    for name, axis in zip(AXES, found):
        if not callable(getattr(axis, "set", None)):
            raise ScanError(f"axis {name} ({type(axis).__name__}) is not Movable: it has no set()")
    return found


def check_detector(detector):
    """Refuse a detector without the signals and the trigger a step scan uses."""
    missing = [name for name in DETECTOR_SIGNALS + DETECTOR_READINGS if not hasattr(detector, name)]
    if not callable(getattr(detector, "trigger", None)):
        missing.append("trigger()")
    if missing:
        raise ScanError(f"detector {type(detector).__name__} has no {', '.join(missing)}; a brdf_scan detector "
                        f"sets {', '.join(DETECTOR_SIGNALS)} and reads {', '.join(DETECTOR_READINGS)}")


def plan_sensor(plan):
    """The sensor model of the plan's rig (the reference rig's when the plan names none)."""
    table = (plan.rig or {}).get("sensor")
    return RigModel.default().sensor if table is None else SensorModel.from_dict(table)


def positive_int(value, name, minimum):
    """``value`` if it is a whole number >= ``minimum``, else ScanError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ScanError(f"{name} {value!r} is not a whole number >= {minimum}")
    return value


def check_options(plan, md, references_every, exposure, skip, saturation_retries, sensor, lamp):
    """The options both plans take, checked (:class:`ScanError` naming what is wrong)."""
    references_every = positive_int(references_every, "references_every", 0)
    saturation_retries = positive_int(saturation_retries, "saturation_retries", 0)
    try:
        skip = {int(e) for e in skip}
    except (TypeError, ValueError):
        raise ScanError(f"skip {skip!r} is not a collection of plan entry numbers") from None
    if sensor is None:
        sensor = plan_sensor(plan)
    elif not isinstance(sensor, SensorModel):
        raise ScanError(f"sensor {type(sensor).__name__} is not a gonio SensorModel")
    if md is not None and not isinstance(md, Mapping):
        raise ScanError(f"md {type(md).__name__} is not a mapping of metadata")
    if exposure is not None and not (isinstance(exposure, str) or
                                     (isinstance(exposure, (int, float)) and not isinstance(exposure, bool)
                                      and math.isfinite(exposure))):
        raise ScanError(f"exposure {exposure!r} is neither 'auto' nor a number of ms")
    if lamp is not None and not callable(getattr(lamp, "set", None)):
        raise ScanError(f"lamp {type(lamp).__name__} is not Movable: it has no set()")
    return md, references_every, exposure, skip, saturation_retries, sensor, lamp
