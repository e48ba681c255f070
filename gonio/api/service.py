"""What a running service holds: the store, the run engine, the online reconstructions, the devices.

The HTTP layer (:mod:`gonio.api.app`) is thin; everything it answers comes
from one :class:`Service`, so the same behaviour is reachable from Python
(tests, scripts) without HTTP::

    service = Service("gonio.sqlite").open()
    device = service.add_device(simulator={"material": "glossy-plastic", "speed": 0.0})
    plan = service.create_plan(rate=0.005, seed=1)
    run = service.create_run(plan["id"], device["id"])
    service.start_run(run["id"])
    service.run_view(run["id"])["progress"]
    service.close()

The service is a facade over the parts that do the work:
:class:`~gonio.api.devices.DeviceRegistry` (ports and the simulators it
launches), :class:`~gonio.api.reconstructions.Reconstructions` (the online
reconstruction of each run) and :class:`~gonio.api.outputs.Outputs` (the
files it sends); it keeps the plans and the runs' views itself.

Threads: the run engine measures in its own threads, every online
reconstruction and simulator launch has its own, and the HTTP handlers call
the blocking methods here from a worker thread.  The methods a progress
poll uses (:meth:`Service.cached_run_view`) read memory only -- the
engine's live counters, the online reconstruction's status and a cache of
each run's row that is refreshed when the engine reports a state change --
so a poll never waits for SQLite or a reconstruction.
"""

from __future__ import annotations

import threading
from pathlib import Path

from ..acquisition import store as _store
from ..acquisition.engine import RunEngine
from ..acquisition.estimate import format_duration
from ..acquisition.planner import make_plan
from ..acquisition.states import ALLOWED_ACTIONS, EventKind, RunState
from ..devices.rig_model import RigModel
from ..jsonable import jsonable
from .devices import DEVICE_PREFIX, DeviceRegistry, device_id_of
from .errors import ServiceError
from .outputs import Outputs
from .reconstructions import Reconstructions

#: How long a pause request waits for the run to stop (the current entry is stored first).
PAUSE_WAIT_S = 15.0
ABORT_WAIT_S = 30.0


def plan_summary(plan_id, data):
    """The figures ``gonio plan`` prints, from a stored plan's dict."""
    counts, travel = data["counts"], data["travel_saved"]
    estimated, full = float(data["estimated_seconds"]), float(data["full_grid_seconds"])
    return {
        "id": plan_id, "created": data.get("created"), "rate": data["rate"], "seed": data["seed"],
        "block": list(data["block"]), "rig": data["rig"].get("name"), "exposure_ms": data["exposure_ms"],
        "readout_ms": data["readout_ms"], "entries": len(data["entries"]),
        "cells_valid": counts["valid"], "cells_sampled": counts["sampled"], "cells_planned": counts["planned"],
        "cells_unreachable": counts["unreachable"],
        "estimated_seconds": estimated, "estimated": format_duration(estimated),
        "full_grid_seconds": full, "full_grid": format_duration(full),
        "full_grid_ratio": full / estimated if estimated > 0 else None,
        "travel_saved_seconds": travel["seconds"], "travel_saved_fraction": travel["fraction"],
        "travel_saved": dict(travel), "counts": dict(counts), "note": data.get("note"),
    }


#: What the ``estimated_render_psnr`` of a run view covers, for a reader of the API.
ESTIMATE_COVERS = ("predicted render PSNR (Metric 1) of the table against the truth, without the truth: held-out "
                   "residuals less the readings' noise, extended to the unmeasured and unreachable cells; the cells "
                   "out of the rig's reach are predicted, never measured (typically within 3 dB, at worst 6)")


def _estimated_psnr(last, final, regions=None):
    """The run view's ``estimated_render_psnr`` (the final table's, else the latest version's), its scope and,
    for the final table, ``estimated_render_psnr_regions``: the PSNR were only one region's cells in error."""
    value, of = final, "final table"
    if value is None and last:
        value, of, regions = last.get("estimated_render_psnr"), f"version at {last.get('readings')} readings", None
    if value is None:
        return {"estimated_render_psnr": None, "estimated_render_psnr_of": None, "estimated_render_psnr_covers": None,
                "estimated_render_psnr_regions": None}
    return {"estimated_render_psnr": value, "estimated_render_psnr_of": of,
            "estimated_render_psnr_covers": ESTIMATE_COVERS, "estimated_render_psnr_regions": regions}


class Service:
    """The store, engine, online reconstructions, devices and simulators of one ``gonio serve``.

    Parameters
    ----------
    db_path : path
        The SQLite store (created if new); ``DB.d/`` beside it holds tables and renders.
    rig : RigModel, optional
        The rig geometry of runs and of plans that name none (default the reference rig).
    every : int, optional
        Readings between two online reconstructions (default a fifth of the plan, at least 1000).
    simulator_args : sequence of str
        Extra ``gonio sim`` arguments for every simulator launched (tests).
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        Make every run's final table by method ``prior`` with it (default: ``fast``).
    """

    def __init__(self, db_path, *, rig=None, every=None, simulator_args=(), prior=None):
        self.db_path = Path(db_path)
        self.data_dir = self.db_path.with_name(self.db_path.name + ".d")
        self.rig = rig if rig is not None else RigModel.default()
        self.every = every
        self.prior = prior
        self.store = None
        self.engine = None
        self.reconstructions = None
        self.outputs = None
        self.interrupted = []
        self.closing = threading.Event()
        self.devices = DeviceRegistry(self.data_dir, rig=self.rig, closing=self.closing,
                                      simulator_args=simulator_args)
        self._engine_runs = set()
        self._run_devices: dict[int, str] = {}
        self._rows: dict[int, dict] = {}
        self._row_versions: dict[int, int] = {}  # bumped by every state change: a row read before it is stale
        self._rows_lock = threading.Lock()
        self._plans: dict[int, dict] = {}
        self._wakers = []

    # ------------------------------------------------------------------ life cycle

    def open(self):
        """Open the store, mark runs a dead service left running as interrupted, relaunch simulators."""
        self.data_dir.mkdir(exist_ok=True)
        self.store = _store.Store(self.db_path)
        self.interrupted = self.store.mark_interrupted()
        self.engine = RunEngine(self.store, device_factory=self.devices.open_device, rig=self.rig)
        self.engine.add_listener(self._on_engine_event)
        self.reconstructions = Reconstructions(self.store, self.engine, self.data_dir, every=self.every,
                                               prior=self.prior)
        self.outputs = Outputs(self.store, self.data_dir, self.reconstructions)
        self.devices.open(self.store)
        for run in self.store.list_runs():  # a final table lost to a crash is made again
            if (run["state"] == RunState.COMPLETED and run["readings"]
                    and not self.reconstructions.table_path(run["id"]).is_file()):
                self.reconstructions.ensure(run)
        return self

    def begin_shutdown(self):
        """Tell the event streams to end (thread-safe; called as soon as the server is asked to stop)."""
        self.closing.set()
        self.notify_streams()

    def close(self):
        """Stop every run (left interrupted, resumable), the reconstructions and the simulators we own."""
        self.begin_shutdown()
        if self.engine is not None:
            self.engine.shutdown(timeout=ABORT_WAIT_S)
        if self.reconstructions is not None:
            self.reconstructions.stop(timeout=5.0)
        self.devices.close()
        if self.store is not None:
            self.store.close()

    # ------------------------------------------------------------------ stream wake-ups

    def add_waker(self, waker):
        """Register a callable run whenever something new may be in the events table (thread-safe callers)."""
        self._wakers.append(waker)

    def notify_streams(self):
        for waker in list(self._wakers):
            try:
                waker()
            except Exception:  # a closed event loop at shutdown
                pass

    def _on_engine_event(self, event):
        if event.get("kind") == EventKind.STATE:
            self._forget_row(event["run_id"])
            self.notify_streams()

    def _forget_row(self, run_id):
        """Drop a run's cached row (reloaded from the store by the next request)."""
        with self._rows_lock:
            self._row_versions[run_id] = self._row_versions.get(run_id, 0) + 1
            self._rows.pop(run_id, None)

    # ------------------------------------------------------------------ devices

    def _busy_runs(self):
        """``{device id: run id}`` of the runs this service's engine is running or holding paused."""
        busy = {}
        for run_id in list(self._engine_runs):
            if self.engine.is_active(run_id):
                busy[device_id_of(self._run_devices.get(run_id, ""))] = run_id
        return busy

    def list_devices(self):
        return self.devices.views(self._busy_runs())

    def get_device(self, device_id):
        return self.devices.view(self.devices.get(device_id), self._busy_runs())

    def add_device(self, url=None, simulator=None):
        """Register a port URL, or launch a simulator and register it once it listens (blocking); its view."""
        return self.devices.view(self.devices.add(url=url, simulator=simulator), self._busy_runs())

    # ------------------------------------------------------------------ plans

    def create_plan(self, rate=None, block=None, seed=0, rig=None, exposure_ms=None, note=None, file=None,
                    **exposure):
        """Make a plan from a rate (``gonio plan``'s work, seconds) or store a plan file; its summary."""
        if file is not None:
            plan_id = self.store.add_plan(file)  # validated: InvalidInput names the field
            data = self.store.get_plan(plan_id)
        else:
            rig_model = self.rig if rig is None else RigModel.from_dict(rig, source="request rig")
            try:
                plan = make_plan(rate, seed=seed, block=block, rig=rig_model, exposure_ms=exposure_ms, note=note,
                                 **exposure)
            except ValueError as error:
                raise ServiceError(422, str(error)) from None
            data = plan.to_dict()
            plan_id = self.store.add_plan(data)
        self._plans[plan_id] = plan_summary(plan_id, data)
        return self._plans[plan_id]

    def get_plan(self, plan_id):
        summary = self._plans.get(plan_id)
        if summary is None:
            summary = self._plans[plan_id] = plan_summary(plan_id, self.store.get_plan(plan_id))
        return summary

    def plan_entries(self, plan_id):
        return self.store.get_plan(plan_id)["entries"]

    def list_plans(self):
        return [self.get_plan(p["id"]) for p in self.store.list_plans()]

    # ------------------------------------------------------------------ run views

    def _load_row(self, run_id):
        """A run's store row plus the last estimate and metrics recorded (for runs no reconstruction follows)."""
        version = self._row_versions.get(run_id, 0)
        row = self.store.get_run(run_id)
        estimate = metrics = final_psnr = regions = None
        for event in self.store.events(run_id, limit=100_000):
            if event["kind"] == EventKind.ESTIMATE:
                estimate = event["data"]
            elif event["kind"] == EventKind.RECONSTRUCTION:
                data = event["data"] or {}
                metrics, final_psnr, regions = data.get("metrics"), data.get("estimated_render_psnr"), data.get(
                    "estimate_regions")
        row["_estimate"], row["_metrics"], row["_estimated_psnr"] = estimate, metrics, final_psnr
        row["_estimate_regions"] = regions
        with self._rows_lock:
            if self._row_versions.get(run_id, 0) == version:  # no state change while we read it
                self._rows[run_id] = row
        return row

    def _view(self, row):
        run_id = row["id"]
        state, done, planned = row["state"], row["readings"], row["planned"]
        rate = eta = None
        if run_id in self._engine_runs and self.engine.is_active(run_id):
            # memory only: the engine's live counters (once its thread has ended, the store's row is the truth)
            progress = self.engine.progress(run_id)
            state, done, planned = progress["state"], progress["done"], progress["planned"]
            rate, eta = progress["readings_per_s"], progress["eta_s"]
        if eta is None and done >= planned:
            eta = 0.0
        online = self.reconstructions.get(run_id)
        if online is not None:
            status = online.status()
            estimate = {"version": status["version"], "readings": status["readings"],
                        "error_estimate": status["error_estimate"], "final": status["final"],
                        "error": status["error"],
                        **_estimated_psnr(status["error_estimate"], status["estimated_render_psnr"],
                                         status["estimate_regions"])}
            metrics = status["metrics"]
            if estimate["version"] == 0 and row["_estimate"] is not None:
                estimate["previous"] = row["_estimate"]
        else:
            estimate = None if row["_estimate"] is None else {
                "version": None, "readings": row["_estimate"].get("readings"), "error_estimate": row["_estimate"],
                "final": self.reconstructions.table_path(run_id).is_file(), "error": None,
                **_estimated_psnr(row["_estimate"], row.get("_estimated_psnr"), row.get("_estimate_regions"))}
            metrics = row["_metrics"]
        return jsonable({
            "id": run_id, "plan_id": row["plan_id"], "device": row["device"], "device_id": device_id_of(row["device"]),
            "state": state, "reason": row["reason"], "allowed": list(ALLOWED_ACTIONS.get(state, ())),
            "created": row["created"], "started": row["started"], "finished": row["finished"],
            "reference": row["reference"], "options": row["options"],
            "progress": {"done": done, "planned": planned, "fraction": done / planned if planned else 1.0,
                         "readings_per_s": rate, "eta_s": eta},
            "estimate": estimate, "metrics": metrics,
        })

    def cached_run_view(self, run_id):
        """The run's view from memory, or None when its row must be read from the store first."""
        row = self._rows.get(run_id)
        return None if row is None else self._view(row)

    def run_view(self, run_id):
        """The run's view (reads the store when its cached row is missing or stale)."""
        row = self._rows.get(run_id)
        if row is None:
            row = self._load_row(run_id)
        return self._view(row)

    def live_progress(self, run_id=None):
        """The engine's counters of the runs it holds (all, or only ``run_id``), from memory."""
        ids = list(self._engine_runs) if run_id is None else [run_id] if run_id in self._engine_runs else []
        views = []
        for rid in sorted(ids):
            if not self.engine.is_active(rid):
                continue
            p = self.engine.progress(rid)
            views.append(jsonable({"run_id": rid, "state": p["state"], "done": p["done"], "planned": p["planned"],
                                 "readings_per_s": p["readings_per_s"], "eta_s": p["eta_s"]}))
        return views

    def list_runs(self):
        return [self._view(self._rows.get(row["id"]) or self._load_row(row["id"])) for row in self.store.list_runs()]

    # ------------------------------------------------------------------ run actions

    def create_run(self, plan_id, device_id, reference=None, exposure_ms=None, every=None, exposure=None):
        self.get_plan(plan_id)  # NotFound -> 404 naming the plan
        self.devices.get(device_id)
        options = {}
        if exposure_ms is not None:
            options["exposure_ms"] = float(exposure_ms)
        if every is not None:
            options["every"] = int(every)
        options.update({key: value for key, value in (exposure or {}).items() if value is not None})
        run_id = self.store.create_run(plan_id, f"{DEVICE_PREFIX}{device_id}", reference=reference, options=options)
        return self.run_view(run_id)

    def _act(self, run_id, action, *args):
        run = self.store.get_run(run_id)  # NotFound -> 404
        self._run_devices[run_id] = run["device"]
        # The engine waits for a run's thread that is ending, and answers a
        # resume once the run is running again.
        getattr(self.engine, action)(run_id, *args)
        if action in ("start", "resume"):
            self._engine_runs.add(run_id)
            self.reconstructions.ensure(run)
        self._forget_row(run_id)
        return self.run_view(run_id)

    def start_run(self, run_id):
        return self._act(run_id, "start")

    def resume_run(self, run_id):
        return self._act(run_id, "resume")

    def pause_run(self, run_id):
        return self._act(run_id, "pause", True, PAUSE_WAIT_S)

    def abort_run(self, run_id, reason=None):
        self.store.get_run(run_id)
        self.engine.abort(run_id, reason=reason or "aborted through the API", timeout=ABORT_WAIT_S)
        self._forget_row(run_id)
        return self.run_view(run_id)

    # ------------------------------------------------------------------ readings, events and files

    def readings_page(self, run_id, after, limit):
        readings = self.store.readings(run_id, after=after, limit=limit)
        return {"run_id": run_id, "readings": readings,
                "next": readings[-1]["id"] if len(readings) == limit else None,
                "last_id": readings[-1]["id"] if readings else after}

    def events_page(self, run_id, after, limit):
        events = self.store.events(run_id, after=after, limit=limit)
        return {"events": jsonable(events), "next": events[-1]["id"] if len(events) == limit else None,
                "last_id": events[-1]["id"] if events else after}

    def export(self, run_id, kind):
        """A scratch file of the run's readings as ``csv`` or ``npz``; the caller sends and deletes it."""
        return self.outputs.export(run_id, kind)

    def table_file(self, run_id):
        """``(path, info)`` of the run's latest table as a MERL file."""
        return self.outputs.table_file(run_id)

    def render_file(self, run_id):
        """``(path, info)`` of the three sphere renders of the latest estimate."""
        return self.outputs.render_file(run_id)

    def comparison_file(self, run_id):
        """``(path, info)`` of the reference / estimate / error picture (run with a reference only)."""
        return self.outputs.comparison_file(run_id)

    def export_file(self, run_id, format_name, model="principled"):
        """``(path, info)`` of the latest table in a renderer's format (:mod:`gonio.export`), its record beside it."""
        return self.outputs.export_file(run_id, format_name, model)

    def provenance(self, run_id, format_name=None, model="principled"):
        """The provenance record of the run's latest table (of its export as ``format_name`` when given)."""
        return self.outputs.provenance(run_id, format_name, model)


__all__ = ["ABORT_WAIT_S", "PAUSE_WAIT_S", "Service", "plan_summary"]
