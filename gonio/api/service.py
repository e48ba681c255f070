"""What a running service holds: the store, the run engine, the online reconstructions, the devices.

The HTTP layer (:mod:`gonio.api.app`) is thin; everything it answers comes
from one :class:`Service`, so the same behaviour is reachable from Python
(tests, scripts) without HTTP.  Threads: the run engine measures in its own
threads, every online reconstruction and simulator launch has its own, and
the HTTP handlers call the blocking methods here from a worker thread.  The
methods a progress poll uses (:meth:`Service.cached_run_view`) read memory
only -- the engine's live counters, the online reconstruction's status and a
cache of each run's row that is refreshed when the engine reports a state
change -- so a poll never waits for SQLite or a reconstruction.

Devices are registered in the store (schema 2) and referred to by runs as
``device:ID``; the engine's device factory resolves that to the device's
port when the run opens it, so a simulator relaunched on another port after
a restart still serves its runs.  A simulator device is a ``gonio sim``
process the service launched and owns: stopped at shutdown, relaunched at
the next start, and killed at the next start if a crash left it behind
(its pid is kept in ``DB.d/simulators.json``).

Files the service writes live in ``DB.d/`` next to the store: the final
table of each run (``run-ID.binary``), the estimate table and renders of the
latest two estimate versions (``run-ID-estimate-VERSION.binary``,
``run-ID-render-VERSION.png``, ``run-ID-comparison-VERSION.png``), and
exports while they are sent.
"""

from __future__ import annotations

import json
import logging
import math
import os
import secrets
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import GonioError
from ..acquisition import store as _store
from ..acquisition.engine import RunEngine
from ..acquisition.online import OnlineReconstruction
from ..acquisition.plan import format_duration, make_plan
from ..acquisition.states import ALLOWED_ACTIONS as ALLOWED
from ..devices.base import DeviceConnectionError
from ..devices.geometry import RigModel
from ..files import write_atomic
from ..jsonable import jsonable

log = logging.getLogger(__name__)

#: Seconds a run waits for its simulator device to (re)start before it fails.
SIMULATOR_WAIT_S = 60.0
#: Online reconstruction every this share of a plan's entries, at least :data:`MIN_EVERY` readings.
EVERY_SHARE = 0.2
MIN_EVERY = 1000
#: How long a pause request waits for the run to stop (the current entry is stored first).
PAUSE_WAIT_S = 15.0
ABORT_WAIT_S = 30.0
DEVICE_PREFIX = "device:"


class ServiceError(GonioError):
    """A request the service refuses; ``status`` is the HTTP status, the message says why and what is accepted."""

    def __init__(self, status, message, **extra):
        super().__init__(message)
        self.status = status
        self.extra = extra


class NoEstimate(ServiceError):
    def __init__(self, message):
        super().__init__(409, message)


@dataclass
class DeviceState:
    """A registered device as the service sees it now."""

    id: int
    kind: str
    spec: dict
    created: float
    url: str | None = None
    status: str = "registered"
    error: str | None = None
    proc: object = None
    ready: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)


def device_id_of(device):
    """The device id of a run's ``device`` field (``device:3`` -> 3), or None for a bare port URL."""
    text = str(device)
    if text.startswith(DEVICE_PREFIX):
        try:
            return int(text[len(DEVICE_PREFIX):])
        except ValueError:
            return None
    return None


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
    """

    def __init__(self, db_path, *, rig=None, every=None, simulator_args=()):
        self.db_path = Path(db_path)
        self.data_dir = self.db_path.with_name(self.db_path.name + ".d")
        self.rig = rig if rig is not None else RigModel.default()
        self.every = every
        self.simulator_args = tuple(str(a) for a in simulator_args)
        self.store = None
        self.engine = None
        self.interrupted = []
        self.closing = threading.Event()
        self._lock = threading.RLock()
        self._devices: dict[int, DeviceState] = {}
        self._online: dict[int, OnlineReconstruction] = {}
        self._generation: dict[int, int] = {}
        self._engine_runs = set()
        self._run_devices: dict[int, str] = {}
        self._rows: dict[int, dict] = {}
        self._row_versions: dict[int, int] = {}  # bumped by every state change: a row read before it is stale
        self._rows_lock = threading.Lock()
        self._plans: dict[int, dict] = {}
        self._references: dict[str, object] = {}
        self._reference_lock = threading.Lock()
        self._artifacts: dict[tuple, tuple] = {}
        self._artifact_locks: dict[tuple, threading.Lock] = {}
        self._wakers = []

    # ------------------------------------------------------------------ life cycle

    def open(self):
        """Open the store, mark runs a dead service left running as interrupted, relaunch simulators."""
        self.data_dir.mkdir(exist_ok=True)
        self.store = _store.Store(self.db_path)
        self.interrupted = self.store.mark_interrupted()
        self.engine = RunEngine(self.store, device_factory=self._open_device, rig=self.rig)
        self.engine.add_listener(self._on_engine_event)
        self._reap_leftover_simulators()
        for record in self.store.list_devices():
            state = DeviceState(record["id"], record["kind"], record["spec"], record["created"])
            if state.kind == "port":
                state.url = state.spec["url"]
                state.ready.set()
            else:
                state.status = "starting"
                threading.Thread(target=self._launch, args=(state,), name=f"gonio-sim-{state.id}",
                                 daemon=True).start()
            self._devices[state.id] = state
        for run in self.store.list_runs():  # a final table lost to a crash is made again
            if run["state"] == "completed" and run["readings"] and not self.table_path(run["id"]).is_file():
                self._ensure_online(run)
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
        for online in list(self._online.values()):
            online.stop(timeout=5.0)
        for state in list(self._devices.values()):
            if state.proc is not None:
                self._stop_simulator(state)
        self._write_pids()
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
        if event.get("kind") == "state":
            self._forget_row(event["run_id"])
            self.notify_streams()

    def _forget_row(self, run_id):
        """Drop a run's cached row (reloaded from the store by the next request)."""
        with self._rows_lock:
            self._row_versions[run_id] = self._row_versions.get(run_id, 0) + 1
            self._rows.pop(run_id, None)

    # ------------------------------------------------------------------ devices

    def _pid_file(self):
        return self.data_dir / "simulators.json"

    def _write_pids(self):
        pids = {str(s.id): s.proc.pid for s in self._devices.values() if s.proc is not None and s.proc.poll() is None}
        try:
            write_atomic(self._pid_file(), json.dumps(pids))
        except OSError:
            log.exception("could not record the simulators' pids")

    def _reap_leftover_simulators(self):
        """Kill simulators a crashed service left running (pid recorded and still a ``gonio sim``).

        A fallback: a simulator ends by itself once the service that started
        it dies (``gonio.sim.launch``: it watches the end of its stdin pipe).
        """
        try:
            pids = json.loads(self._pid_file().read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return
        for pid in pids.values() if isinstance(pids, dict) else ():
            try:
                with open(f"/proc/{int(pid)}/cmdline", "rb") as f:
                    command = f.read().split(b"\0")
            except (OSError, ValueError):
                continue
            if b"gonio" in command and b"sim" in command:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except OSError:
                    pass

    def _simulator_command(self, spec):
        args = ["--speed", repr(float(spec.get("speed", 0.0))), "--seed", str(int(spec.get("seed", 0)))]
        if not spec.get("noise", True):
            args.append("--no-noise")
        return [*args, *self.simulator_args]

    def _launch(self, state):
        """Start the simulator of a device (blocking, a few seconds); sets its status and url."""
        from ..sim.launch import SimulatorStartError, start_simulator

        with state.lock:
            state.ready.clear()
            state.status, state.error = "starting", None
            try:
                proc, url = start_simulator(state.spec["material"], *self._simulator_command(state.spec))
            except (SimulatorStartError, OSError) as error:
                state.status, state.error, state.url, state.proc = "failed", str(error), None, None
                log.error("simulator of device %s did not start: %s", state.id, error)
            else:
                state.proc, state.url, state.status = proc, url, "ready"
                if self.closing.is_set():  # shut down while it was starting
                    self._stop_simulator(state)
            finally:
                state.ready.set()
        self._write_pids()
        return state

    def _stop_simulator(self, state):
        from ..sim.launch import stop_simulator

        proc, state.proc = state.proc, None
        if proc is not None:
            try:
                stop_simulator(proc)
            except Exception:
                log.exception("could not stop the simulator of device %s", state.id)
            log_file = getattr(proc, "stderr_log", None)
            if log_file is not None:
                log_file.close()
        state.status = "stopped"

    def _device(self, device_id):
        state = self._devices.get(device_id)
        if state is None:
            raise ServiceError(404, f"no device with id {device_id}; GET /devices lists them")
        return state

    def _device_url(self, state):
        """The port of a device for a run about to open it: a dead simulator is relaunched first."""
        if state.kind == "port":
            return state.url
        if not state.ready.wait(SIMULATOR_WAIT_S):
            raise DeviceConnectionError(f"the simulator of device {state.id} did not start within "
                                        f"{SIMULATOR_WAIT_S:g} s")
        if not self.closing.is_set() and (state.proc is None or state.proc.poll() is not None):
            self._launch(state)
        if state.status != "ready":
            raise DeviceConnectionError(f"the simulator of device {state.id} is {state.status}: "
                                        f"{(state.error or '').splitlines()[0] if state.error else 'not running'}")
        return state.url

    def _open_device(self, device):
        """The engine's device factory: ``device:ID`` -> the device's port, else the port URL itself."""
        from ..devices.serial_rig import SerialRig

        device_id = device_id_of(device)
        if device_id is None:
            return SerialRig(device, rig=self.rig)
        state = self._devices.get(device_id)
        if state is None:
            raise DeviceConnectionError(f"device {device_id} is not registered with this service")
        return SerialRig(self._device_url(state), rig=self.rig)

    def _busy_runs(self):
        """``{device id: run id}`` of the runs this service's engine is running or holding paused."""
        busy = {}
        for run_id in list(self._engine_runs):
            if self.engine.is_active(run_id):
                busy[device_id_of(self._run_devices.get(run_id, ""))] = run_id
        return busy

    def device_view(self, state, busy=None):
        busy = self._busy_runs() if busy is None else busy
        status = state.status
        if state.kind == "simulator" and status == "ready" and state.proc is not None and state.proc.poll() is not None:
            status = "stopped"
        return {"id": state.id, "kind": state.kind, "url": state.url, "status": status, "error": state.error,
                "simulator": dict(state.spec) if state.kind == "simulator" else None,
                "pid": state.proc.pid if state.proc is not None else None,
                "busy_run": busy.get(state.id), "created": state.created}

    def list_devices(self):
        busy = self._busy_runs()
        return [self.device_view(s, busy) for s in sorted(self._devices.values(), key=lambda s: s.id)]

    def get_device(self, device_id):
        return self.device_view(self._device(device_id))

    def add_device(self, url=None, simulator=None):
        """Register a port URL, or launch a simulator and register it once it listens (blocking)."""
        if url is not None:
            with self._lock:
                for other in self._devices.values():
                    if other.kind == "port" and other.spec.get("url") == url:
                        raise ServiceError(409, f"port {url} is already registered as device {other.id}; "
                                                "use that device id")
                device_id = self.store.add_device("port", {"url": url})
                state = DeviceState(device_id, "port", {"url": url}, time.time(), url=url)
                state.ready.set()
                self._devices[device_id] = state
            return self.device_view(state)
        spec = dict(simulator)
        probe = DeviceState(0, "simulator", spec, time.time())
        self._launch(probe)
        if probe.status != "ready":
            message = (probe.error or "").strip().splitlines()
            last = next((line.strip() for line in reversed(message) if line.strip()), "no output")
            raise ServiceError(422, f"the simulator for material {spec['material']!r} did not start: {last}")
        with self._lock:
            device_id = self.store.add_device("simulator", spec)
            probe.id = device_id
            self._devices[device_id] = probe
        self._write_pids()
        return self.device_view(probe)

    # ------------------------------------------------------------------ plans

    def create_plan(self, rate=None, block=None, seed=0, rig=None, exposure_ms=None, note=None, file=None):
        """Make a plan from a rate (``gonio plan``'s work, seconds) or store a plan file; its summary."""
        if file is not None:
            plan_id = self.store.add_plan(file)  # validated: InvalidInput names the field
            data = self.store.get_plan(plan_id)
        else:
            rig_model = self.rig if rig is None else RigModel.from_dict(rig, source="request rig")
            try:
                plan = make_plan(rate, seed=seed, block=block, rig=rig_model, exposure_ms=exposure_ms, note=note)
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

    # ------------------------------------------------------------------ runs

    def _load_row(self, run_id):
        """A run's store row plus the last estimate and metrics recorded (for runs no reconstruction follows)."""
        version = self._row_versions.get(run_id, 0)
        row = self.store.get_run(run_id)
        estimate = metrics = None
        for event in self.store.events(run_id, limit=100_000):
            if event["kind"] == "estimate":
                estimate = event["data"]
            elif event["kind"] == "reconstruction":
                metrics = (event["data"] or {}).get("metrics")
        row["_estimate"], row["_metrics"] = estimate, metrics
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
        online = self._online.get(run_id)
        if online is not None:
            status = online.status()
            estimate = {"version": status["version"], "readings": status["readings"],
                        "error_estimate": status["error_estimate"], "final": status["final"],
                        "error": status["error"]}
            metrics = status["metrics"]
            if estimate["version"] == 0 and row["_estimate"] is not None:
                estimate["previous"] = row["_estimate"]
        else:
            estimate = None if row["_estimate"] is None else {
                "version": None, "readings": row["_estimate"].get("readings"), "error_estimate": row["_estimate"],
                "final": self.table_path(run_id).is_file(), "error": None}
            metrics = row["_metrics"]
        return jsonable({
            "id": run_id, "plan_id": row["plan_id"], "device": row["device"], "device_id": device_id_of(row["device"]),
            "state": state, "reason": row["reason"], "allowed": list(ALLOWED.get(state, ())),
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

    def create_run(self, plan_id, device_id, reference=None, exposure_ms=None, every=None):
        self.get_plan(plan_id)  # NotFound -> 404 naming the plan
        self._device(device_id)
        options = {}
        if exposure_ms is not None:
            options["exposure_ms"] = float(exposure_ms)
        if every is not None:
            options["every"] = int(every)
        run_id = self.store.create_run(plan_id, f"{DEVICE_PREFIX}{device_id}", reference=reference, options=options)
        return self.run_view(run_id)

    def _every(self, run):
        every = (run.get("options") or {}).get("every") or self.every
        if every:
            return int(every)
        return max(MIN_EVERY, int(math.ceil(EVERY_SHARE * max(run["planned"], 1))))

    def _ensure_online(self, run):
        """The run's online reconstruction, started if it has none (or its last one ended in an error)."""
        run_id = run["id"]
        with self._lock:
            online = self._online.get(run_id)
            if online is not None and online.error is None:
                return online
            if online is not None:
                online.detach()
            reference = run.get("reference")
            online = OnlineReconstruction(
                self.store, run_id, every=self._every(run), output=self.table_path(run_id),
                reference=(lambda: self.reference_table(reference)) if reference else None)
            online.attach(self.engine).start()
            self._online[run_id] = online
            self._generation[run_id] = self._generation.get(run_id, 0) + 1
            return online

    def _act(self, run_id, action, *args):
        run = self.store.get_run(run_id)  # NotFound -> 404
        self._run_devices[run_id] = run["device"]
        # The engine waits for a run's thread that is ending, and answers a
        # resume once the run is running again.
        getattr(self.engine, action)(run_id, *args)
        if action in ("start", "resume"):
            self._engine_runs.add(run_id)
            self._ensure_online(run)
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

    # ------------------------------------------------------------------ readings and events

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
        """Write run's readings as ``csv`` or ``npz`` to a scratch file; the caller sends and deletes it."""
        self.store.get_run(run_id)
        path = self.data_dir / f".export-{run_id}-{secrets.token_hex(6)}.{kind}"
        (self.store.export_csv if kind == "csv" else self.store.export_npz)(run_id, path)
        return path

    # ------------------------------------------------------------------ tables and renders

    def table_path(self, run_id):
        return self.data_dir / f"run-{run_id}.binary"

    def reference_table(self, name):
        """A reference table by built-in name or path, loaded once (rendering one takes seconds)."""
        from ..reconstruction.materials import load_material

        with self._reference_lock:
            table = self._references.get(name)
            if table is None:
                table = load_material(name)
                table.setflags(write=False)
                self._references[name] = table
            return table

    def _estimate(self, run_id):
        """``(key, table or None, path or None, info)`` of the run's latest estimate; NoEstimate if none."""
        online = self._online.get(run_id)
        if online is not None:
            current = online.current()
            if current["table"] is not None:
                key = (self._generation.get(run_id, 0), current["version"])
                info = {"version": current["version"], "readings": current["readings"], "final": current["final"]}
                path = online.final_path if current["final"] and online.final_path is not None else None
                return key, current["table"], path, info
        run = self.store.get_run(run_id)
        path = self.table_path(run_id)
        if run["state"] == "completed" and path.is_file():
            return ("file", path.stat().st_mtime_ns), None, path, {"version": None, "readings": run["readings"],
                                                                    "final": True}
        if run["state"] == "completed" and run["readings"]:
            self._ensure_online(run)
            raise NoEstimate(f"run {run_id} is completed and its final table is being reconstructed; "
                             "try again in a few seconds")
        waiting = (f"the first estimate comes after {self._every(run):,} readings "
                   f"({run['readings']:,} so far)") if run["state"] not in ("aborted",) else "it was aborted"
        raise NoEstimate(f"run {run_id} ({run['state']}) has no reconstructed table yet: {waiting}")

    def _artifact(self, run_id, kind, key, make):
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
            suffix = "binary" if kind == "estimate" else "png"
            tag = "-".join(str(part) for part in key)
            path = self.data_dir / f"run-{run_id}-{kind}-{tag}.{suffix}"
            make(path)
            history = [*history, (key, path)]
            for _, old in history[:-2]:
                old.unlink(missing_ok=True)
            self._artifacts[slot] = history[-2:]
            return path

    def table_file(self, run_id):
        """``(path, info)`` of the run's latest table as a MERL file (written once per estimate version)."""
        from ..reconstruction.merl import write_merl

        key, table, path, info = self._estimate(run_id)
        if path is not None:
            return path, info
        return self._artifact(run_id, "estimate", key, lambda p: write_merl(p, table)), info

    def _table_of(self, table, path):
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
                                    "\"reference\": a built-in material or a MERL .binary path")
        key, table, path, info = self._estimate(run_id)
        online = self._online.get(run_id)
        metrics = online.metrics if online is not None and info["final"] else None

        def make(p):
            candidate = self._table_of(table, path)
            which = "final table" if info["final"] else f"estimate v{info['version']}"
            title = f"run {run_id}: {which}, {info['readings']:,} readings, against {Path(run['reference']).name}"
            comparison_png(self.reference_table(run["reference"]), candidate, p, metrics=metrics, title=title)

        return self._artifact(run_id, "comparison", key, make), info


__all__ = ["DeviceState", "NoEstimate", "Service", "ServiceError", "device_id_of", "plan_summary"]
