"""The provenance record: what an exported table is, where it came from and what was done to it.

A renderer's user who is handed a BRDF file asks the same questions every
time (mitsuba2 issue 367): are the values a BRDF or a BRDF times cos, a
reflectance factor, which white reference were they divided by, which
corrections were applied, how much of the table was measured and how much
filled in, and by which software.  :func:`run_record` answers them for a run
of the sample store, :func:`table_record` for a table named by a material or
a file; :func:`write_sidecar` writes the record as ``OUT.provenance.json``
beside the exported file, and the formats that have a free metadata field
carry the same record inside (:mod:`gonio.export`)::

    from gonio.acquisition.store import Store
    from gonio.export.provenance import run_record, table_record, write_sidecar

    with Store("gonio-demo/demo.sqlite", read_only=True) as store:
        record = run_record(store, 1)
    write_sidecar("glossy-plastic.binary", record)      # glossy-plastic.binary.provenance.json
    record = table_record("merl/dark-red-paint")        # a shipped material: a neural fit of MERL data

A record is a JSON-able dict (format ``gonio-provenance``, version
:data:`VERSION`); its keys are documented in ``docs/export.md``.  Nothing in
it is typed in by hand: every figure is read from the store, the plan, the
rig file, the table or the running software.  The run's own facts (its white
references, corrections and readings) are gathered by
:mod:`gonio.export.run_facts`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import GonioError
from ..files import read_text, write_atomic
from ..jsonable import jsonable
from ..reconstruction.geometry import geometric_valid_mask
from ..reconstruction.grid import CHANNEL_SCALE, TABLE_SHAPE
from . import run_facts

__all__ = ["FORMAT", "QUANTITY", "SIDECAR_SUFFIX", "VERSION", "ProvenanceError", "file_digest", "final_table_path",
           "output_record",
           "read_sidecar", "run_record", "sidecar_path", "software", "table_record", "table_summary",
           "write_run_sidecar", "write_sidecar"]

#: The record's format name and version (a reader checks both).
FORMAT = "gonio-provenance"
VERSION = 1
#: What every gonio table holds: the answer to "BRDF or BRDF x cos or reflectance factor?".
QUANTITY = {
    "name": "BRDF",
    "symbol": "f_r(omega_i, omega_o)",
    "unit": "1/sr",
    "definition": "outgoing radiance per unit incident irradiance, L_o / (E_i), for light from omega_i seen "
                  "from omega_o",
    "times_cos_theta_i": False,
    "reflectance_factor": False,
    "note": "not a reflectance factor (that is pi f_r, unitless) and not multiplied by cos(theta_i); a renderer "
            "that wants f_r cos(theta_i) multiplies by it. A Lambertian white of albedo 1 is 1/pi = 0.3183 /sr.",
}
#: The channels of every table and how a MERL file stores them.
CHANNELS = {
    "names": ["red", "green", "blue"],
    "what": "the rig sensor's three colour channels (RGB), each divided by the same channel of the white "
            "reference; no colour transform is applied",
    "merl_file_scale": list(CHANNEL_SCALE),
    "merl_file_note": "a MERL .binary file stores f_r / scale per channel (scale 1/1500, 1.15/1500, 1.66/1500 "
                      "for red, green, blue, as MERL's BRDFRead.cpp); gonio's readers and writers apply it",
}
#: The grid every table is on.
LAYOUT = {
    "grid": "MERL isotropic half/difference-angle grid (Rusinkiewicz coordinates), Matusik et al. 2003",
    "shape": list(TABLE_SHAPE),
    "axes": ["theta_h", "theta_d", "phi_d", "channel"],
    "theta_h": "90 bins, non-linear: theta_h = (i / 90)^2 * 90 deg",
    "theta_d": "90 bins of 1 deg over [0, 90) deg",
    "phi_d": "180 bins of 1 deg over [0, 180) deg (reciprocity folds the other half)",
    "isotropic": True,
    "invalid_cells": "cells with a direction below the horizon hold a negative value (-1 in a MERL file)",
}
#: The built-in analytic materials, in words (gonio.reconstruction.materials has the formulas).
BUILTIN_MODELS = {
    "glossy-plastic": "a red Lambertian base under a GGX clear coat (roughness 0.08, Schlick F0 0.04)",
    "rough-metal": "a GGX conductor (roughness 0.3, Schlick F0 1.0, 0.78, 0.34)",
    "fabric": "an Oren-Nayar green diffuse (sigma 0.6) with a sheen lobe",
}
#: Suffix of the sidecar file written beside an exported file: ``OUT`` -> ``OUT.provenance.json``.
SIDECAR_SUFFIX = ".provenance.json"
#: The largest sidecar :func:`read_sidecar` reads.
MAX_SIDECAR_BYTES = 16 * 2 ** 20


class ProvenanceError(GonioError, ValueError):
    """A provenance record that cannot be made or read (a bad sidecar, a run with nothing to describe)."""


# --------------------------------------------------------------------------- software


def _repository_root() -> Path:
    return Path(__file__).resolve().parents[2]


@functools.lru_cache(maxsize=1)
def _commit():
    """``(commit, dirty)`` of the checkout gonio runs from, or ``(None, None)`` outside a git checkout."""
    root = _repository_root()
    if not (root / ".git").exists():
        return None, None
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5)
        status = subprocess.run(["git", "status", "--porcelain", "--", "gonio"], cwd=root,
                                capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None, None
    if head.returncode != 0:
        return None, None
    return head.stdout.strip() or None, (bool(status.stdout.strip()) if status.returncode == 0 else None)


def software() -> dict:
    """The software that made the record: gonio's version and git commit (None outside a checkout), Python, numpy."""
    commit, dirty = _commit()
    return {"name": "gonio", "version": __version__, "commit": commit, "dirty": dirty,
            "python": platform.python_version(), "numpy": np.__version__, "platform": platform.platform()}


# --------------------------------------------------------------------------- a table's own figures


def table_summary(table) -> dict:
    """What a table holds, for a reader to check a file against: valid cells, per-channel range and median (1/sr).

    Raises :class:`ProvenanceError` for an array that is not a MERL table.
    """
    table = np.asarray(table)
    if table.shape != TABLE_SHAPE:
        raise ProvenanceError(f"a table has shape {TABLE_SHAPE}, not {table.shape}")
    valid = geometric_valid_mask()
    values = table[valid].astype(np.float64, copy=False)
    finite = np.isfinite(values).all(axis=1)
    good = values[finite]
    summary = {"valid_cells": int(valid.sum()), "non_finite_cells": int((~finite).sum()),
               "negative_valid_cells": int((good < 0).any(axis=1).sum())}
    if good.size:
        summary.update(min=good.min(axis=0).tolist(), median=np.median(good, axis=0).tolist(),
                       max=good.max(axis=0).tolist())
    return summary


def file_digest(path) -> str:
    """The SHA-256 of a file's bytes, hex (ties a sidecar to the file it describes)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _iso(seconds):
    return None if seconds is None else time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(float(seconds)))


def _base(source, table=None) -> dict:
    record = {"format": FORMAT, "version": VERSION, "created": _iso(time.time()), "software": software(),
              "quantity": dict(QUANTITY), "channels": dict(CHANNELS), "layout": dict(LAYOUT), "source": source}
    if table is not None:
        record["table"] = table_summary(table)
    return record


# --------------------------------------------------------------------------- a table named by a user


def _file_source(path):
    """The source of a table file, with the record of the sidecar beside it (if gonio wrote one) as upstream."""
    path = Path(path).expanduser()
    stat = path.stat()
    source = {"kind": "file", "path": str(path.resolve()), "bytes": stat.st_size, "sha256": file_digest(path),
              "modified": _iso(stat.st_mtime)}
    sidecar = sidecar_path(path)
    if sidecar.is_file():
        try:
            upstream = read_sidecar(sidecar)
        except ProvenanceError as error:  # a damaged sidecar does not stop an export: the record says so
            source["note"] = f"the sidecar beside the file cannot be read, so its facts are unknown: {error}"
            return source
        recorded = (upstream.get("output") or {}).get("sha256")
        source["upstream"] = upstream
        source["upstream_matches"] = recorded == source["sha256"] if recorded else None
        if recorded and recorded != source["sha256"]:
            source["note"] = (f"{sidecar.name} describes another version of this file (its sha256 differs): the "
                              "file was changed after gonio wrote it")
    else:
        source["note"] = ("a table file gonio did not describe (no " + sidecar.name + " beside it): its "
                          "measurement and corrections are unknown to gonio")
    return source


def _named_source(name):
    """The source of a built-in or shipped material, or None when ``name`` is not one."""
    from ..reconstruction.materials import is_builtin, shipped

    if is_builtin(name):
        return {"kind": "builtin", "name": name,
                "what": "an analytic material built into gonio (gonio.reconstruction.materials), evaluated on "
                        "the grid: no measurement",
                "model": BUILTIN_MODELS.get(name)}
    found = shipped(name)
    if found is None:
        return None
    from ..reconstruction.measured import SOURCES

    db, material = found
    return {"kind": "shipped", "name": f"{db}/{material}", "database": db, "database_source": SOURCES[db],
            "what": "a neural fit (Sztrajman, Rainer, Ritschel and Weyrich, CGF 2021, MIT licence) of a measured "
                    "table of that database, evaluated on the grid by gonio: smoother than the measurement, "
                    "with its noise and artefacts gone"}


def table_record(source, *, table=None, reconstruction=None, note=None) -> dict:
    """The record of a table named by ``source``: a built-in material, a shipped one (``merl/dark-red-paint``)
    or a MERL file (whose own sidecar, if gonio wrote one, is kept whole as ``source.upstream``).

    Parameters
    ----------
    source : str or path
        What the user named.
    table : array, optional
        The table itself, summarised as ``table`` (valid cells, range, median per channel).
    reconstruction : dict, optional
        How the table was made, if the caller knows (``{"method": ...}``).
    note : str, optional
        Free text kept as ``note``.
    """
    text = os.fspath(source)
    described = _named_source(text)
    if described is None:
        path = Path(text).expanduser()
        if not path.is_file():
            raise ProvenanceError(f"table {text}: not a built-in or shipped material and no such file")
        described = _file_source(path)
    record = _base(described, table)
    upstream = described.get("upstream")
    for key in ("white_reference", "rig", "plan", "reconstruction", "corrections", "uncertainty", "coverage"):
        if upstream and key in upstream:
            record[key] = upstream[key]  # the file's facts are the upstream record's
    if reconstruction is not None:
        record["reconstruction"] = reconstruction
    elif described["kind"] in ("builtin", "shipped"):
        record["reconstruction"] = None  # evaluated on every cell: nothing reconstructed
    if note:
        record["note"] = str(note)
    return jsonable(record)


# --------------------------------------------------------------------------- a run of the store


def run_record(store, run_id, *, table=None, estimate=None, store_path=None) -> dict:
    """The record of run ``run_id`` of ``store``: its source (run, device, reference), white reference,
    rig and reach, plan, reconstruction (method, prior, online error estimate), corrections, uncertainty
    summary and coverage.

    Parameters
    ----------
    store : :class:`~gonio.acquisition.store.Store`
        The sample store (a read-only one does).
    run_id : int
        The run.
    table : array, optional
        The table the record goes with (summarised as ``table``).
    estimate : dict, optional
        Which estimate the table is (``{"version", "readings", "final"}``, as the service's outputs say):
        an intermediate estimate is the online preview's ``fast`` table, not the final method's.
    store_path : path, optional
        The store's file, named in ``source`` (default: the store's own path).

    Raises the store's ``NotFound`` for an unknown run.
    """
    run = store.get_run(run_id)
    plan = store.get_plan(run["plan_id"])
    events = run_facts.all_events(store, run_id)
    arrays = store.reading_arrays(run_id)
    calibrations = store.calibrations(run_id)
    path = store_path if store_path is not None else getattr(store, "path", None)
    source = {"kind": "run", "run": int(run_id), "store": None if path is None else str(Path(path).resolve()),
              "device": run["device"], "identity": run_facts.last_data(events, "connected", "identity"),
              "state": run["state"], "reason": run.get("reason"), "created": _iso(run["created"]),
              "started": _iso(run.get("started")), "finished": _iso(run.get("finished")),
              "reference": run.get("reference"), "readings": run["readings"], "planned": run["planned"]}
    record = _base(source, table)
    rig = plan.get("rig") or {}
    record["white_reference"] = run_facts.white_reference(calibrations, events)
    record["rig"] = {"file": rig, "reach": run_facts.reach(rig)}
    record["plan"] = run_facts.plan_summary(run["plan_id"], plan)
    record["reconstruction"] = run_facts.reconstruction(events, estimate)
    record["corrections"] = run_facts.corrections(arrays, calibrations, events)
    record["uncertainty"] = run_facts.uncertainty(arrays)
    record["coverage"] = run_facts.coverage(arrays, record["rig"]["reach"])
    return jsonable(record)


def final_table_path(store, run_id) -> Path:
    """The file of run ``run_id``'s final table, as its online reconstruction recorded it (event ``reconstruction``).

    Raises :class:`ProvenanceError` when the run has none (not completed, reconstructed without a file)
    or the file is gone.
    """
    run = store.get_run(run_id)
    path = run_facts.last_data(run_facts.all_events(store, run_id), "reconstruction", "path")
    if not path:
        raise ProvenanceError(f"run {run_id} ({run['state']}) has no final table file: a completed run's online "
                              "reconstruction writes one (gonio acquire -o, gonio demo, gonio serve)")
    if not Path(path).is_file():
        raise ProvenanceError(f"run {run_id}'s final table {path} is gone (moved or deleted)")
    return Path(path)


# --------------------------------------------------------------------------- the output and the sidecar


def output_record(path, format_name, *, embedded=False, fit=None) -> dict:
    """``record["output"]``: the file written (name, format, bytes, SHA-256) and whether it carries the record."""
    path = Path(path)
    out = {"format": format_name, "file": path.name, "bytes": path.stat().st_size, "sha256": file_digest(path),
           "record_embedded": bool(embedded), "written": _iso(time.time())}
    if fit is not None:
        out["fit"] = fit
    return out


def sidecar_path(path) -> Path:
    """Where the sidecar of the file at ``path`` goes: ``PATH.provenance.json``."""
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


def write_sidecar(path, record) -> Path:
    """Write ``record`` as ``PATH.provenance.json`` beside the file at ``path`` (atomically); the sidecar's path.

    Raises :class:`ProvenanceError` for a record that is not a gonio provenance record or not JSON-able.
    """
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise ProvenanceError(f"not a {FORMAT} record (a dict with format {FORMAT!r})")
    try:
        text = json.dumps(jsonable(record), indent=1, allow_nan=False, sort_keys=False) + "\n"
    except (TypeError, ValueError) as error:
        raise ProvenanceError(f"the provenance record is not JSON-able: {error}") from None
    target = sidecar_path(path)
    write_atomic(target, text)
    return target


def write_run_sidecar(db, run_id, table_path) -> Path:
    """The sidecar of a run's table file that ``gonio demo`` and ``gonio acquire`` write beside it: the run's
    record (the store read without a lock, beside its writer) with the file as ``output``; its path."""
    from ..acquisition.store import Store
    from ..reconstruction.merl import read_merl

    with Store(db, read_only=True) as store:
        record = run_record(store, run_id, table=read_merl(table_path), estimate={"final": True}, store_path=db)
    record["output"] = output_record(table_path, "merl")
    return write_sidecar(table_path, record)


def read_sidecar(path) -> dict:
    """The record of a sidecar file (``X.provenance.json``); :class:`ProvenanceError` says what is wrong."""
    def refuse(problem):
        return ProvenanceError(f"provenance file {path}: {problem}")

    text = read_text(path, refuse, max_bytes=MAX_SIDECAR_BYTES)
    try:
        record = json.loads(text)
    except json.JSONDecodeError as error:
        raise refuse(f"is not JSON ({error.msg} at line {error.lineno}, column {error.colno})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise refuse(f"is not a {FORMAT} record (no \"format\": \"{FORMAT}\")")
    if not isinstance(record.get("version"), int) or record["version"] > VERSION:
        raise refuse(f"has version {record.get('version')!r}; this gonio reads version {VERSION} and older")
    return record
