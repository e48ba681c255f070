"""The files a service sends for a run: readings exports, the reconstructed table, its pictures and its exports.

Everything lives in ``DB.d/`` next to the store: the final table of each
run (``run-ID.binary``, written by its online reconstruction), the estimate
table and renders of the latest two estimate versions
(``run-ID-estimate-VERSION.binary``, ``run-ID-render-VERSION.png``,
``run-ID-comparison-VERSION.png``), and exports while they are sent.  Each
method answers ``(path, info)``, ``info`` saying which estimate the file
is of (``version``, ``readings``, ``final``); a run with no estimate yet
raises :class:`~gonio.api.errors.NoEstimate` (409).  The table in a
renderer's format (:mod:`gonio.export`) is one more file per estimate, with
its provenance record beside it (``....provenance.json``), and the record
itself is :meth:`Outputs.provenance`::

    outputs = Outputs(store, data_dir, reconstructions)
    path, info = outputs.table_file(run_id)
    path, info = outputs.render_file(run_id)
    path, info = outputs.export_file(run_id, "mitsuba")      # run-ID-export-mitsuba-....bsdf
    record = outputs.provenance(run_id)
"""

from __future__ import annotations

import secrets
import threading
from pathlib import Path

from ..acquisition.states import RunState
from ..export.provenance import sidecar_path
from .errors import NoEstimate, ServiceError


class Outputs:
    """The exports, tables and renders of a service's runs, each made once per estimate version.

    Parameters
    ----------
    store : Store
        The service's store.
    data_dir : path
        The service's ``DB.d/``.
    reconstructions : Reconstructions
        The runs' online reconstructions (the estimates come from them, or from the final table's file).
    """

    def __init__(self, store, data_dir, reconstructions):
        self.store = store
        self.data_dir = Path(data_dir)
        self.reconstructions = reconstructions
        self._lock = threading.Lock()
        self._artifacts: dict[tuple, tuple] = {}
        self._artifact_locks: dict[tuple, threading.Lock] = {}
        self._records: dict[int, tuple] = {}  # run -> (estimate key, provenance record of that estimate)
        self._fits: dict[tuple, tuple] = {}  # (run, model) -> (estimate key, fit of that estimate)
        self._fit_lock = threading.Lock()

    def export(self, run_id, kind):
        """Write run's readings as ``csv`` or ``npz`` to a scratch file; the caller sends and deletes it."""
        self.store.get_run(run_id)
        path = self.data_dir / f".export-{run_id}-{secrets.token_hex(6)}.{kind}"
        (self.store.export_csv if kind == "csv" else self.store.export_npz)(run_id, path)
        return path

    def _estimate(self, run_id):
        """``(key, table or None, path or None, info)`` of the run's latest estimate; NoEstimate if none."""
        reconstructions = self.reconstructions
        online = reconstructions.get(run_id)
        if online is not None:
            current = online.current()
            if current["table"] is not None:
                key = (reconstructions.generation(run_id), current["version"])
                info = {"version": current["version"], "readings": current["readings"], "final": current["final"]}
                path = online.final_path if current["final"] and online.final_path is not None else None
                return key, current["table"], path, info
        run = self.store.get_run(run_id)
        path = reconstructions.table_path(run_id)
        if run["state"] == RunState.COMPLETED and path.is_file():
            return ("file", path.stat().st_mtime_ns), None, path, {"version": None, "readings": run["readings"],
                                                                    "final": True}
        if run["state"] == RunState.COMPLETED and run["readings"]:
            reconstructions.ensure(run)
            raise NoEstimate(f"run {run_id} is completed and its final table is being reconstructed; "
                             "try again in a few seconds")
        waiting = (f"the first estimate comes after {reconstructions.every_of(run):,} readings "
                   f"({run['readings']:,} so far)") if run["state"] != RunState.ABORTED else "it was aborted"
        raise NoEstimate(f"run {run_id} ({run['state']}) has no reconstructed table yet: {waiting}")

    def _artifact(self, run_id, kind, key, make, suffix=None):
        """The file of ``kind`` for estimate ``key``, made by ``make(path)`` once per estimate.

        Each version gets its own file name, published only once complete,
        so a response already sending the previous one is never cut short;
        the one before the previous is deleted.
        """
        slot = (run_id, kind)
        with self._lock:
            lock = self._artifact_locks.setdefault(slot, threading.Lock())
        with lock:
            history = self._artifacts.get(slot, ())
            if history and history[-1][0] == key and history[-1][1].is_file():
                return history[-1][1]
            suffix = suffix or ("binary" if kind == "estimate" else "png")
            tag = "-".join(str(part) for part in key)
            path = self.data_dir / f"run-{run_id}-{kind}-{tag}.{suffix}"
            make(path)
            history = [*history, (key, path)]
            for _, old in history[:-2]:
                old.unlink(missing_ok=True)
                sidecar_path(old).unlink(missing_ok=True)  # an export's provenance record goes with it
            self._artifacts[slot] = history[-2:]
            return path

    def table_file(self, run_id):
        """``(path, info)`` of the run's latest table as a MERL file (written once per estimate version)."""
        from ..reconstruction.merl import write_merl

        key, table, path, info = self._estimate(run_id)
        if path is not None:
            return path, info
        return self._artifact(run_id, "estimate", key, lambda p: write_merl(p, table)), info

    @staticmethod
    def _table_of(table, path):
        from ..reconstruction.merl import read_merl

        return table if table is not None else read_merl(path)

    def render_file(self, run_id):
        """``(path, info)`` of the three sphere renders of the latest estimate (rendered once per version)."""
        from ..reconstruction.pictures import render_png

        key, table, path, info = self._estimate(run_id)
        return self._artifact(run_id, "render", key, lambda p: render_png(self._table_of(table, path), p)), info

    def comparison_file(self, run_id):
        """``(path, info)`` of the reference / estimate / error picture (run with a reference only)."""
        from ..reconstruction.pictures import comparison_png

        run = self.store.get_run(run_id)
        if not run["reference"]:
            raise ServiceError(404, f"run {run_id} has no reference table to compare with; create the run with "
                                    "\"reference\": a built-in or shipped material or a MERL .binary path")
        key, table, path, info = self._estimate(run_id)
        online = self.reconstructions.get(run_id)
        metrics = online.metrics if online is not None and info["final"] else None

        def make(p):
            candidate = self._table_of(table, path)
            which = "final table" if info["final"] else f"estimate v{info['version']}"
            title = f"run {run_id}: {which}, {info['readings']:,} readings, against {Path(run['reference']).name}"
            comparison_png(self.reconstructions.reference_table(run["reference"]), candidate, p, metrics=metrics,
                           title=title)

        return self._artifact(run_id, "comparison", key, make), info


    # ----------------------------------------------------------------- exports and their provenance

    def _record(self, run_id, key, table, info):
        """The run's provenance record for the estimate ``key`` (made once per estimate: it reads every reading)."""
        from ..export.provenance import run_record

        with self._lock:
            cached = self._records.get(run_id)
        if cached is not None and cached[0] == key:
            return cached[1]
        record = run_record(self.store, run_id, table=table, estimate=info)
        with self._lock:
            self._records[run_id] = (key, record)
        return record

    def _fit(self, run_id, key, table, model):
        """The analytic ``model`` fitted to the estimate ``key`` (one fit serves the three fitted formats)."""
        from ..export import fit_table

        with self._fit_lock:  # one fit at a time: two formats asked at once share the first one's
            cached = self._fits.get((run_id, model))
            if cached is not None and cached[0] == key:
                return cached[1]
            fit = fit_table(table, model)
            self._fits[(run_id, model)] = (key, fit)
            return fit

    def export_file(self, run_id, format_name, model="principled"):
        """``(path, info)`` of the latest table exported as ``format_name`` (:data:`gonio.export.FORMATS`), with its
        provenance sidecar beside it (``path`` + ``.provenance.json``); made once per estimate version and model.

        A format whose writer this gonio lacks is a 501.
        """
        from ..export import ExportError, export_table, get_format

        spec = get_format(format_name)
        key, table, path, info = self._estimate(run_id)

        def make(p):
            candidate = self._table_of(table, path)
            record = self._record(run_id, key, candidate, info)
            try:
                export_table(candidate, spec.name, p, record, model=model,
                             fit=self._fit(run_id, key, candidate, model) if spec.fitted else None)
            except ExportError as error:
                p.unlink(missing_ok=True)
                raise ServiceError(501, str(error)) from None

        kind = f"export-{spec.name}" + (f"-{model}" if spec.fitted else "")
        return self._artifact(run_id, kind, key, make, suffix=spec.suffix.lstrip(".")), info

    def provenance(self, run_id, format_name=None, model="principled"):
        """The provenance record of the run's latest table: of the export as ``format_name`` (its sidecar, with the
        file's size and SHA-256) when given, else of the table ``table_file`` sends; a run without a table yet
        gets the record of its readings, plan and rig (no ``table``, ``reconstruction`` null)."""
        import json

        from ..export.provenance import run_record

        if format_name is not None:
            path, _ = self.export_file(run_id, format_name, model)
            return json.loads(sidecar_path(path).read_text(encoding="utf-8"))
        try:
            key, table, path, info = self._estimate(run_id)
        except NoEstimate:
            return run_record(self.store, run_id)
        return self._record(run_id, key, self._table_of(table, path), info)


__all__ = ["Outputs"]
