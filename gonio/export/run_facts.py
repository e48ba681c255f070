"""The facts of one run that go into its provenance record, each read from the store (pure functions of its rows).

:func:`gonio.export.provenance.run_record` calls these; each takes what the
store gives (``store.reading_arrays``, ``store.calibrations``, the run's
events) and returns a JSON-able dict, so each part of the record can be
tested on its own rows.  What a correction *does* is said in words beside its
figures, for a reader who never saw gonio's code: the record is the answer to
"which corrections were applied to these values".
"""

from __future__ import annotations

import time

import numpy as np

from ..acquisition.drift import MAX_STEP, MAX_TOTAL, lamp_check, lamp_signal
from ..reconstruction.geometry import geometric_valid_mask

__all__ = ["all_events", "corrections", "coverage", "last_data", "plan_summary", "reach", "reconstruction",
           "uncertainty", "white_reference"]

#: Events read per page.
_PAGE = 10_000
#: The protocol's saturation flag (``gonio.devices.protocol.Flag.SATURATED``).
_SATURATED = 0x0010


def _iso(seconds):
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(float(seconds)))


def all_events(store, run_id) -> list[dict]:
    """Every stored event of the run, in order (paged through the store)."""
    events, after = [], 0
    while True:
        page = store.events(run_id, after=after, limit=_PAGE)
        events += page
        if len(page) < _PAGE:
            return events
        after = page[-1]["id"]


def last_data(events, kind, key=None):
    """The data of the last event of ``kind`` (or its ``key``), or None."""
    for event in reversed(events):
        if event["kind"] == kind:
            data = event.get("data") or {}
            return data if key is None else data.get(key)
    return None


def _of_kind(events, kind):
    return [event.get("data") or {} for event in events if event["kind"] == kind]


def _spread(values):
    """``{"min", "median", "max"}`` of finite values, or None."""
    values = np.asarray(values, dtype=float).reshape(-1)
    values = values[np.isfinite(values)]
    if not values.size:
        return None
    return {"min": float(values.min()), "median": float(np.median(values)), "max": float(values.max())}


def white_reference(calibrations, events) -> dict:
    """The white reference every reading was divided by: what it is, how often it was taken, how it moved."""
    record = {
        "what": "the rig's lamp-monitor detector (protocol REF): it reads what a perfect 1/sr reflector would at "
                "normal incidence, so (counts - dark) / ((REF - dark) * cos(theta_i)) is f_r in 1/sr "
                "(docs/protocol.md section 6)",
        "calibration": "the detector's own factory calibration against a white standard, as the rig reports it; "
                       "gonio does not re-calibrate it, it checks the dark level and follows the lamp",
        "references": len(calibrations),
    }
    if not calibrations:
        record["note"] = "no lamp reference stored: the run has no calibrated reflectance"
        return record
    times, signal = lamp_signal(calibrations)
    record.update(first=_iso(times[0]), last=_iso(times[-1]),
                  exposure_ms=sorted({float(c["exposure_ms"]) for c in calibrations}),
                  gain=sorted({int(c["gain"]) for c in calibrations}),
                  signal_per_gain_ms={"first": signal[0].tolist(), "last": signal[-1].tolist()})
    if times.size >= 2:
        step = float(np.max(np.abs(signal[1:] / signal[:-1] - 1.0)))
        total = float(np.max(np.abs(signal / signal[0] - 1.0)))
        problem = lamp_check(calibrations)
        record["lamp"] = {"max_step": step, "total": total, "max_step_corrected": MAX_STEP,
                          "max_total_corrected": MAX_TOTAL, "in_range": problem is None,
                          "message": None if problem is None else problem["message"]}
    checks = [data for data in _of_kind(events, "calibration") if data.get("dark_residual") is not None]
    why = {}
    for data in _of_kind(events, "calibration"):
        why[str(data.get("why"))] = why.get(str(data.get("why")), 0) + 1
    record["taken"] = why
    if checks:
        residual = np.abs(np.array([c["dark_residual"] for c in checks], dtype=float))
        record["dark_checks"] = {"count": len(checks), "max_abs_residual_counts": float(residual.max()),
                                 "what": "a lamp-off exposure compared with the dark level the rig reports"}
    return record


def reach(rig) -> dict:
    """What the run's rig (its plan's rig file, as a dict) can measure of the grid's valid cells.

    ``{"valid", "reachable", "unreachable", "grazing", "blocked", "azimuth_range", ...}``
    (:meth:`gonio.devices.rig_model.RigModel.unreachable_report`); the default rig for a plan naming none.
    """
    from ..devices.rig_file import RigConfigError
    from ..devices.rig_model import RigModel

    default = RigModel.default()
    try:
        model = RigModel.from_dict(rig) if rig else default
    except RigConfigError as error:
        return {"error": f"the plan's rig file cannot be read again: {error}"}
    if model == default:
        model = default  # its reach is computed once per process
    report = model.unreachable_report()
    report["reachable_share"] = report["reachable"] / report["valid"] if report["valid"] else None
    report["rig"] = model.name
    return report


def plan_summary(plan_id, plan) -> dict:
    """The plan's settings and counts (everything but its entries, which the store keeps)."""
    summary = {key: value for key, value in plan.items() if key not in ("entries", "rig", "home_pose_deg")}
    summary["id"] = int(plan_id)
    summary["entries"] = len(plan.get("entries") or ())
    return summary


def _prior_words(prior):
    if not prior:
        return None
    return {**prior, "what": "principal components of measured tables in the log domain, fitted to the readings "
                             "as a MAP estimate where no reading constrains the table (docs/prior.md)"}


def reconstruction(events, estimate=None) -> dict | None:
    """How the table was made from the readings: the final reconstruction's method and prior, or the online
    estimate it is; with the last held-out error estimate (no ground truth used) and, when the run had a
    reference, the metrics against it.  None when nothing was reconstructed yet."""
    final = last_data(events, "reconstruction")
    held_out = last_data(events, "estimate")
    if estimate is not None and not estimate.get("final"):
        version = estimate.get("version")
        record = {"table": f"online estimate version {version} from {estimate.get('readings')} readings (not the "
                           "final table)", "method": "fast (online preview settings)", "final": False,
                  "version": version, "readings": estimate.get("readings")}
    elif final is not None:
        record = {"table": "the final table from all readings", "final": True, "method": final.get("method"),
                  "version": final.get("version"), "readings": final.get("readings"),
                  "seconds": final.get("seconds"), "prior": _prior_words(final.get("prior")),
                  "noise": final.get("noise"),
                  "estimated_render_psnr": final.get("estimated_render_psnr"),
                  "metrics_against_reference": final.get("metrics")}
    elif held_out is None:
        return None
    else:
        record = {"table": "no final table yet", "final": False}
    record["method_words"] = {
        "fast": "gonio's global 3-D DCT l1 solve of log(f_r + eps) (FISTA), measured cells weighted by their "
                "standard deviation (docs/reconstruction.md)",
        "prior": "fast's solve, with a learned prior filling what no reading constrains (docs/prior.md)",
    }.get(str(record.get("method", "")).split(" ")[0])
    if held_out is not None:
        record["held_out_estimate"] = {key: held_out.get(key) for key in (
            "version", "readings", "held_out", "edge_held_out", "log_rmse", "psnr", "estimated_render_psnr")}
    return record


def corrections(arrays, calibrations, events) -> list[dict]:
    """Every correction between a raw count and a table value, each ``{"name", "applied", "how", ...figures}``,
    and what gonio does *not* correct (``applied`` False)."""
    n = int(np.asarray(arrays["cells"]).size)
    dark = _spread(arrays["dark"])
    exposure = _spread(arrays["exposure_ms"])
    flags = np.asarray(arrays["flags"], dtype=np.int64)
    reflectance = np.asarray(arrays["reflectance"], dtype=float).reshape(-1, 3)
    policy = last_data(events, "connected", "policy")
    counters = {}
    for data in _of_kind(events, "exposure"):
        for key in ("pre", "remeasured_dark", "remeasured_saturated", "exposures"):
            counters[key] = counters.get(key, 0) + int(data.get(key) or 0)
    cells, repeats = np.unique(np.asarray(arrays["cells"]), return_counts=True)
    references = len(calibrations)
    return [
        {"name": "dark", "applied": n > 0,
         "how": "the dark level the rig reports with each reading is subtracted from its counts, and the "
                "reference's from the reference",
         "dark_counts": dark},
        {"name": "white_reference", "applied": n > 0,
         "how": "divided by the lamp reference's dark-subtracted signal per unit of gain and exposure "
                "(white_reference)"},
        {"name": "cos_theta_i", "applied": n > 0,
         "how": "divided by cos(theta_i) of the reading's pose, so the values are f_r, not f_r cos(theta_i)"},
        {"name": "exposure", "applied": n > 0,
         "how": "each reading at its own exposure and gain; the reference's signal is scaled linearly by gain x "
                "exposure to it (exact for a linear sensor, which the rig's sensor model assumes)",
         "exposure_ms": exposure, "distinct_exposures": int(np.unique(arrays["exposure_ms"]).size),
         "policy": policy, "counters": counters or None},
        {"name": "lamp_drift", "applied": references >= 2,
         "how": "each reading re-normalised by the lamp signal interpolated linearly in time between the "
                "references before and after it (gonio.acquisition.drift); needs two references",
         "references": references},
        {"name": "saturation", "applied": True,
         "how": "a saturated reading is taken again shorter and never turned into reflectance",
         "saturated_readings_stored": int(((flags & _SATURATED) != 0).sum()),
         "retakes": counters.get("remeasured_saturated")},
        {"name": "repeats", "applied": bool((repeats > 1).any()),
         "how": "a cell read more than once gets the inverse-variance mean of its readings "
                "(gonio.reconstruction.readings)", "cells_read_more_than_once": int((repeats > 1).sum()),
         "cells": int(cells.size)},
        {"name": "uncalibrated", "applied": bool(np.isnan(reflectance).any()),
         "how": "readings without a reflectance (no lamp reference) are left out",
         "readings": int(np.isnan(reflectance).any(axis=1).sum())},
        {"name": "not_corrected", "applied": False,
         "how": "not corrected by gonio: stray light, the sensor's spectral response (channels are the "
                "sensor's RGB, no colour transform), sample tilt and flatness, the beam's and the detector's "
                "solid angles (each reading is taken as a point sample of f_r at its cell's centre)"},
    ]


def uncertainty(arrays) -> dict | None:
    """The readings' standard deviations (shot and read noise through dark subtraction and the reference,
    docs/sensor.md) summarised per channel, relative to the reading; None when no reading carries one."""
    sigma = np.asarray(arrays["sigma"], dtype=float).reshape(-1, 3)
    rho = np.asarray(arrays["reflectance"], dtype=float).reshape(-1, 3)
    known = np.isfinite(sigma).all(axis=1) & np.isfinite(rho).all(axis=1)
    if not known.any():
        return None
    relative = sigma[known] / np.maximum(np.abs(rho[known]), 1e-300)
    return {
        "what": "standard deviation of each reading's f_r from the sensor's shot and read noise and the lamp "
                "reference's, through the dark subtraction and the normalisation (docs/sensor.md)",
        "readings_with_sigma": int(known.sum()), "readings": int(sigma.shape[0]),
        "relative_median": np.median(relative, axis=0).tolist(),
        "relative_p95": np.percentile(relative, 95, axis=0).tolist(),
        "relative_max": relative.max(axis=0).tolist(),
        "absolute_median_per_sr": np.median(sigma[known], axis=0).tolist(),
        "table_note": "these are the readings' own; the reconstructed cells' error is estimated by the held-out "
                      "readings (reconstruction.held_out_estimate)",
    }


def coverage(arrays, reach_report) -> dict:
    """How much of the table was measured: distinct valid cells read, against the valid and the reachable."""
    cells = np.unique(np.asarray(arrays["cells"], dtype=np.int64))
    valid = geometric_valid_mask().reshape(-1)
    cells = cells[(cells >= 0) & (cells < valid.size)]
    measured = int(valid[cells].sum())
    total = int(valid.sum())
    reachable = reach_report.get("reachable") if isinstance(reach_report, dict) else None
    return {"measured_cells": measured, "valid_cells": total, "measured_share": measured / total,
            "reachable_cells": reachable,
            "measured_share_of_reachable": (measured / reachable) if reachable else None,
            "what": "the other valid cells are reconstructed (see reconstruction); those beyond the rig's reach "
                    "have no reading near them and are extrapolated"}
