"""How the store's rows read back: the columns each query selects, and the dict (or arrays) a row becomes.

Each ``*_COLUMNS`` tuple is the order in which the store selects a table's
columns, and the matching function turns one such row into what
:class:`~gonio.acquisition.store.Store` returns (and the API sends on)::

    row = conn.execute(f"SELECT {', '.join(DEVICE_COLUMNS)} FROM devices WHERE id = 1").fetchone()
    device_dict(row)        # {"id": 1, "created": ..., "kind": "port", "spec": {"url": ...}}

JSON columns are parsed, the r, g, b and angle columns gathered into lists,
and reflectance that was not calibrated (NULL), like a standard deviation
that is unknown (NULL: a version 2 store's readings), is ``None`` in a dict
and NaN in :func:`reading_arrays`.
"""

from __future__ import annotations

import json

import numpy as np

__all__ = ["CALIBRATION_COLUMNS", "DEVICE_COLUMNS", "EVENT_COLUMNS", "READING_COLUMNS", "RUN_COLUMNS",
           "calibration_dict", "device_dict", "event_dict", "reading_arrays", "reading_dict", "run_dict"]

#: The columns of ``readings``, in table order (also the header of a CSV export).
READING_COLUMNS = ("id", "run_id", "entry", "cell", "la", "le", "sa", "se", "r", "g", "b", "dark", "full_well",
                   "exposure_ms", "gain", "flags", "time", "reflectance_r", "reflectance_g", "reflectance_b",
                   "sigma_r", "sigma_g", "sigma_b")

RUN_COLUMNS = ("id", "plan_id", "device", "state", "created", "started", "finished", "reason", "reference",
               "options")

DEVICE_COLUMNS = ("id", "created", "kind", "spec")

CALIBRATION_COLUMNS = ("id", "run_id", "time", "exposure_ms", "gain", "ref_r", "ref_g", "ref_b", "dark")

EVENT_COLUMNS = ("id", "run_id", "time", "kind", "data")


def run_dict(row, readings, planned) -> dict:
    """A run (``RUN_COLUMNS``) with its number of ``readings`` and of ``planned`` entries."""
    run = dict(zip(RUN_COLUMNS, row))
    run["options"] = json.loads(run["options"]) if run["options"] else {}
    run["readings"] = int(readings)
    run["planned"] = planned
    return run


def device_dict(row) -> dict:
    """A device (``DEVICE_COLUMNS``): ``{"id", "created", "kind", "spec"}``."""
    return {"id": row[0], "created": row[1], "kind": row[2], "spec": json.loads(row[3])}


def calibration_dict(row) -> dict:
    """A calibration (``CALIBRATION_COLUMNS``): ``{"id", "run_id", "time", "exposure_ms", "gain", "ref", "dark"}``."""
    return {"id": row[0], "run_id": row[1], "time": row[2], "exposure_ms": row[3], "gain": row[4],
            "ref": [row[5], row[6], row[7]], "dark": row[8]}


def event_dict(row) -> dict:
    """An event (``EVENT_COLUMNS``): ``{"id", "run_id", "time", "kind", "data"}``, data parsed."""
    return {"id": row[0], "run_id": row[1], "time": row[2], "kind": row[3],
            "data": None if row[4] is None else json.loads(row[4])}


def reading_dict(row) -> dict:
    """A reading (``READING_COLUMNS``): id, run_id, entry, cell, pose_deg [4], counts [3], dark, full_well,
    exposure_ms, gain, flags, time, reflectance [3] or None, sigma [3] or None (its standard deviation)."""
    r = dict(zip(READING_COLUMNS, row))
    rho = [r.pop("reflectance_r"), r.pop("reflectance_g"), r.pop("reflectance_b")]
    sigma = [r.pop("sigma_r"), r.pop("sigma_g"), r.pop("sigma_b")]
    return {
        "id": r["id"], "run_id": r["run_id"], "entry": r["entry"], "cell": r["cell"],
        "pose_deg": [r["la"], r["le"], r["sa"], r["se"]], "counts": [r["r"], r["g"], r["b"]],
        "dark": r["dark"], "full_well": r["full_well"], "exposure_ms": r["exposure_ms"], "gain": r["gain"],
        "flags": r["flags"], "time": r["time"], "reflectance": None if rho[0] is None else rho,
        "sigma": None if sigma[0] is None else sigma,
    }


def reading_arrays(rows) -> dict:
    """Readings (``READING_COLUMNS``) as the arrays of
    :meth:`Store.reading_arrays <gonio.acquisition.store.Store.reading_arrays>`."""
    columns = dict(zip(READING_COLUMNS, zip(*rows))) if rows else {name: () for name in READING_COLUMNS}

    def ints(name):
        return np.array(columns[name], dtype=np.int64).reshape(-1)

    def floats(*names):
        data = [[np.nan if v is None else v for v in columns[name]] for name in names]
        array = np.array(data, dtype=float).reshape(len(names), -1).T
        return array[:, 0].copy() if len(names) == 1 else np.ascontiguousarray(array)

    return {
        "ids": ints("id"), "entries": ints("entry"), "cells": ints("cell"),
        "pose_deg": floats("la", "le", "sa", "se"), "counts": floats("r", "g", "b"),
        "dark": floats("dark"), "full_well": floats("full_well"), "exposure_ms": floats("exposure_ms"),
        "gain": ints("gain"), "flags": ints("flags"), "time": floats("time"),
        "reflectance": floats("reflectance_r", "reflectance_g", "reflectance_b"),
        "sigma": floats("sigma_r", "sigma_g", "sigma_b"),
    }
