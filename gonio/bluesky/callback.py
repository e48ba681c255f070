"""A Bluesky document callback that keeps a :func:`~gonio.bluesky.plans.brdf_scan` in gonio's sample store.

Subscribe it to a ``RunEngine`` (or pass it with the plan) and every
reading of the scan lands in gonio's store as a run of the same schema as
``gonio acquire`` writes -- so ``gonio serve``, the dashboard, the CSV and
npz exports, ``gonio acquire --run`` and the online reconstruction all work
on it -- while gonio's :class:`~gonio.acquisition.online.OnlineReconstruction`
re-estimates the table as the readings arrive::

    from bluesky import RunEngine
    from gonio.bluesky.callback import GonioCallback
    from gonio.bluesky.plans import brdf_scan

    RE = RunEngine(context_managers=[])
    callback = GonioCallback("runs.sqlite", every=2000, reference="glossy-plastic", output="table.binary")
    callback.watch(RE)                       # RE pauses and resumes become the run's paused / running
    RE(brdf_scan(plan, rig.axes, rig.detector), callback)
    callback.progress()                      # while it runs: {"done", "planned", "estimate", ...}
    result = callback.wait()                 # once stopped: AcquireResult (as gonio acquire --json)
    print(result.state, result.readings, result.metrics)

Documents, in order:

- ``start`` with ``md["gonio"]`` (what ``brdf_scan`` puts there): the plan
  is stored and a run of it created (``run_id`` given: that run goes on, its
  plan checked to be the same), the run set running, the online
  reconstruction started;
- ``descriptor``: which stream is which (``primary`` readings,
  ``reference`` white references);
- ``event`` / ``event_page`` of ``primary``: the reading is queued to a
  batched writer (committed in its own thread, one disk flush per batch,
  as ``gonio acquire``'s).  An entry seen before (a
  RunEngine pause in the middle of an entry rewinds and measures it again)
  is not stored again and is counted in ``duplicates``; the store itself
  refuses a second reading of an entry, whichever process wrote the first;
- ``event`` of ``reference``: stored as a calibration (what the drift
  correction interpolates) with an event ``calibration``;
- ``stop``: everything queued is committed, then the run's end state is
  stored: ``completed`` when every planned entry has a reading, else
  ``interrupted`` (``RE.stop()``: go on later with ``skip``), ``aborted``
  (``RE.abort()``) or ``failed`` (an exception, with the reason).  The
  online reconstruction then makes the final table of a completed run.

One callback follows one run; make a new one for the next scan.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

from ..acquisition.online import DEFAULT_EVERY, OnlineReconstruction
from ..acquisition.plan import Plan
from ..acquisition.session import AcquireResult
from ..acquisition.states import EventKind, RunState
from ..acquisition.store import NotFound, Store
from ..acquisition.writer import COMMIT_WAIT_S
from ..errors import GonioError
from .plans import MD_VERSION, PRIMARY, REFERENCE

__all__ = ["CallbackError", "GonioCallback"]

#: The store's event kind recording the Bluesky run a store run came from.
BLUESKY_EVENT = "bluesky"
#: RunEngine states that are a paused run for gonio's store, and those that are a running one.
_RE_PAUSED = ("paused",)
_RE_RUNNING = ("running",)


class _BatchWriter:
    """Commits a run's readings in batches in a thread of its own; handing one over costs an append.

    gonio's :class:`~gonio.acquisition.writer.ReadingWriter` wakes its
    thread for every reading, which in a RunEngine's event loop costs a
    switch of the interpreter lock per event; here the writer thread comes
    every :data:`~gonio.acquisition.writer.COMMIT_WAIT_S` and takes what
    has arrived, in one transaction (``Store.add_readings``: an entry the
    store holds already is skipped).  ``committed(count)`` is called in the
    writer's thread after each transaction.  :meth:`drain` returns once
    everything put so far is committed (re-raising the writer's error).
    """

    def __init__(self, store, run_id, committed):
        self.store = store
        self.run_id = run_id
        self.committed = committed
        self.error = None
        self._pending = []
        self._lock = threading.Lock()
        self._written = threading.Condition(self._lock)
        self._put = self._done = 0
        self._closing = False
        self._wake = threading.Event()
        self.thread = threading.Thread(target=self._loop, name=f"gonio-bluesky-{run_id}-writer", daemon=True)
        self.thread.start()

    def put(self, row):
        if self.error is not None:
            raise self.error
        with self._lock:
            self._pending.append(row)
            self._put += 1

    def drain(self):
        with self._written:
            target = self._put
            self._wake.set()
            self._written.wait_for(lambda: self._done >= target or self.error is not None)
        if self.error is not None:
            raise self.error

    def close(self):
        self._closing = True
        self._wake.set()
        self.thread.join()

    def _loop(self):
        try:
            while True:
                self._wake.wait(COMMIT_WAIT_S)
                self._wake.clear()
                with self._lock:
                    rows, self._pending = self._pending, []
                    closing = self._closing
                if rows and self.error is None:
                    try:
                        self.store.add_readings(self.run_id, rows)
                    except BaseException as error:
                        self.error = error
                    else:
                        self.committed(len(rows))
                with self._written:
                    self._done += len(rows)
                    self._written.notify_all()
                if closing and not self._pending:
                    return
        finally:
            try:
                self.store.release_thread()
            except Exception:
                pass


class CallbackError(GonioError, ValueError):
    """The documents are not those of a ``brdf_scan`` this callback can store; the message says why."""


def _nan_to_none(values):
    values = [float(v) for v in values]
    return None if any(v != v for v in values) else values


class GonioCallback:
    """Store a ``brdf_scan``'s readings as a gonio run and reconstruct it online (see the module's docstring).

    Parameters
    ----------
    store : Store or path
        gonio's sample store (a path: opened as the writer here, closed by :meth:`close`; runs a dead
        process left running are marked interrupted first, as ``gonio acquire`` does).
    run_id : int, optional
        Go on with this run of the store (paused, failed or interrupted) instead of creating one; the
        scan's plan must be the run's.  Pass ``skip=callback.measured_entries()`` to ``brdf_scan``.
    device : str, optional
        What the store records as the run's device (default ``bluesky:<start uid>``).
    every : int
        Readings between two online reconstructions.
    reference : str, optional
        Ground truth to score the final table against (a material name or a table file).
    output : path, optional
        Where to write the final table (MERL ``.binary``).
    prior : Prior, optional
        Make the final table by method ``prior`` with it (default ``fast``).
    online : bool
        Reconstruct online (False: only store the readings).
    one_core : bool
        Intermediate reconstructions in a worker process on one core (as ``gonio acquire``).
    """

    def __init__(self, store, *, run_id=None, device=None, every=DEFAULT_EVERY, reference=None, output=None,
                 prior=None, online=True, one_core=True):
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise CallbackError(f"every {every!r} is not a number of readings >= 1")
        if reference is not None:
            from ..reconstruction.materials import check_material

            check_material(reference, "reference")  # now, not after the scan
        self._owns_store = not isinstance(store, Store)
        self.store = Store(Path(store)) if self._owns_store else store
        if self._owns_store:
            self.store.mark_interrupted()
        self.run_id = run_id
        if run_id is not None:
            try:
                self.store.get_run(run_id)
            except NotFound as error:
                raise NotFound(f"{self.store.path}: {error}") from None
        self.device = device
        self.every = every
        self.reference = reference
        self.output = output
        self.prior = prior
        self.reconstruct = bool(online)
        self.one_core = bool(one_core)
        self.online = None
        self.writer = None
        self.planned = None
        self.duplicates = 0
        self.references = 0
        self.done = 0
        self.session_readings = 0
        self.start_uid = None
        self.exit_status = None
        self._keys = None
        self._streams = {}
        self._seen = set()
        self._entries = {}
        self._t0 = self._t_end = None
        self._lock = threading.Lock()
        self._next_wake = every
        self._stopped = threading.Event()
        self._result = None

    # ------------------------------------------------------------------ the documents

    def __call__(self, name, doc):
        handler = getattr(self, f"_{name}", None)
        if handler is not None:
            handler(doc)

    def _start(self, doc):
        if self.start_uid is not None:
            raise CallbackError(f"this GonioCallback already follows run {self.start_uid}; make one per scan")
        gonio = doc.get("gonio")
        if not isinstance(gonio, dict) or "plan" not in gonio or "keys" not in gonio:
            raise CallbackError(f"start document {doc.get('uid')} has no md['gonio'] plan: "
                                "it is not a gonio brdf_scan")
        if gonio.get("version") != MD_VERSION:
            raise CallbackError(f"md['gonio'] version {gonio.get('version')!r}: this gonio reads version {MD_VERSION}")
        plan = Plan.from_dict(gonio["plan"], source=f"start document {doc.get('uid')}")
        self.start_uid = doc["uid"]
        self._keys = gonio["keys"]
        self._entries = {int(e): (int(c), [float(a) for a in p])
                         for e, c, p in zip(plan.entry_ids, plan.cells, plan.poses_deg)}
        self.planned = len(plan)
        store = self.store
        if self.run_id is None:
            exposure = (gonio.get("exposure") or {}).get("exposure")
            options = {"reference_every": int(gonio.get("references_every", 0)),
                       "saturation_retries": int(gonio.get("saturation_retries", 0))}
            if exposure is not None:
                options["exposure"] = exposure
            plan_id = store.add_plan(plan.to_dict())
            self.run_id = store.create_run(plan_id, self.device or f"bluesky:{self.start_uid}",
                                           reference=self.reference, options=options)
        else:
            stored = store.get_plan(store.get_run(self.run_id)["plan_id"])
            if [(int(e["entry"]), int(e["cell"])) for e in stored["entries"]] != \
                    [(e, c) for e, (c, _) in self._entries.items()]:
                raise CallbackError(f"the scan's plan is not the plan of run {self.run_id}: go on with a run "
                                    "with the plan it was made with")
        self._seen = store.measured_entries(self.run_id)
        self.done = len(self._seen)
        self._next_wake = self.done + self.every
        state = store.get_run(self.run_id)["state"]
        if state != RunState.RUNNING:
            store.set_state(self.run_id, RunState.RUNNING)
        store.add_event(self.run_id, BLUESKY_EVENT, {"start_uid": self.start_uid, "scan_id": doc.get("scan_id"),
                                                     "plan_name": doc.get("plan_name"), "resume_at": self.done})
        self.writer = _BatchWriter(store, self.run_id, self._committed)
        if self.reconstruct:
            self.online = OnlineReconstruction(store, self.run_id, every=self.every, output=self.output,
                                               reference=self.reference, prior=self.prior,
                                               one_core=self.one_core).start()
        self._t0 = time.perf_counter()

    def _descriptor(self, doc):
        self._streams[doc["uid"]] = doc.get("name")

    def _event(self, doc):
        stream = self._streams.get(doc.get("descriptor"))
        if stream == PRIMARY:
            self._reading(doc["data"], doc.get("timestamps", {}), doc.get("time"))
        elif stream == REFERENCE:
            self._reference(doc["data"], doc.get("timestamps", {}), doc.get("time"))

    def _event_page(self, doc):
        data, stamps = doc["data"], doc.get("timestamps", {})
        for i, when in enumerate(doc.get("time", [])):
            self._event({"descriptor": doc.get("descriptor"), "time": when,
                         "data": {key: values[i] for key, values in data.items()},
                         "timestamps": {key: values[i] for key, values in stamps.items()}})

    def _reading(self, data, stamps, when):
        point, detector = self._keys["point"], self._keys["detector"]
        entry = int(data[point["entry"]])
        if entry in self._seen:
            self.duplicates += 1  # measured again after a RunEngine rewind: the first reading stays
            return
        if entry not in self._entries:
            raise CallbackError(f"event of entry {entry}, which is not in the scan's plan")
        self._seen.add(entry)
        cell, pose_deg = self._entries[entry]
        counts = [float(data[detector[f"counts_{c}"]]) for c in "rgb"]
        args = (entry, cell, pose_deg, counts, float(data[detector["dark"]]), float(data[detector["full_well"]]),
                float(data[point["exposure_ms"]]), int(data[detector["gain"]]), int(data[point["flags"]]),
                float(stamps.get(detector["counts_r"], when)))
        self.writer.put((*args, _nan_to_none([data[k] for k in point["reflectance"]]),
                         _nan_to_none([data[k] for k in point["sigma"]])))
        self.session_readings += 1

    def _reference(self, data, stamps, when):
        detector, ref = self._keys["detector"], self._keys["reference"]
        # the stream's own counts, dark and gain keys where it has them (a flyer's), else the detector's
        counts_keys = ref.get("counts") or [detector[f"counts_{c}"] for c in "rgb"]
        counts = [float(data[key]) for key in counts_keys]
        exposure, gain = float(data[ref["exposure_ms"]]), int(data[ref.get("gain", detector["gain"])])
        dark = float(data[ref.get("dark", detector["dark"])])
        moment = float(stamps.get(counts_keys[0], when))
        self.store.add_calibration(self.run_id, exposure, gain, counts, dark, time=moment)
        record = {"exposure_ms": exposure, "gain": gain, "counts": counts, "dark": dark, "time": moment,
                  "after_readings": self.done, "why": "bluesky", "index": int(data[ref["index"]])}
        lamp_off = [float(data[key]) for key in ref.get("lamp_off", ()) if key in data]
        if lamp_off and all(math.isfinite(x) for x in lamp_off):  # the dark check taken with this reference
            record["dark_counts"] = lamp_off
            record["dark_residual"] = [x - dark for x in lamp_off]
        self.store.add_event(self.run_id, EventKind.CALIBRATION, record)
        self.references += 1

    def _committed(self, count):
        """In the writer's thread, once readings are committed: count them, wake the online reconstruction."""
        with self._lock:
            self.done += count
            wake = self.online is not None and self.done >= self._next_wake
            if wake:
                self._next_wake = self.done + self.every
        if wake:
            self.online.wake()

    def _stop(self, doc):
        if self.run_id is None or self.writer is None:
            return
        self._t_end = time.perf_counter()
        self.exit_status = doc.get("exit_status")
        reason = doc.get("reason") or None
        try:
            self.writer.drain()
        except Exception as error:
            self.exit_status, reason = "fail", f"the store refused a reading: {type(error).__name__}: {error}"
        finally:
            self.writer.close()
        missing = self.planned - len(self.store.measured_entries(self.run_id))
        if self.exit_status == "success":
            state = RunState.COMPLETED if missing == 0 else RunState.INTERRUPTED
            if missing:
                reason = f"the Bluesky run stopped with {missing} of {self.planned} entries unmeasured"
        elif self.exit_status == "abort":
            state, reason = RunState.ABORTED, reason or "aborted in the RunEngine"
        else:
            state, reason = RunState.FAILED, reason or f"the Bluesky run ended {self.exit_status}"
        self.store.add_event(self.run_id, BLUESKY_EVENT, {"stop_uid": doc.get("uid"), "exit_status": self.exit_status,
                                                          "duplicates": self.duplicates,
                                                          "num_events": doc.get("num_events")})
        self.store.set_state(self.run_id, state, reason=reason)
        if self.online is not None:
            self.online.wake()
        self._stopped.set()

    # ------------------------------------------------------------------ RunEngine states

    def watch(self, RE):
        """Mirror ``RE``'s pauses in the store (run ``paused`` while the RunEngine is paused); returns ``RE``.

        Chains to a ``state_hook`` the RunEngine already had.
        """
        previous = RE.state_hook

        def hook(new, old):
            try:
                self._re_state(str(new))
            finally:
                if previous is not None:
                    previous(new, old)

        RE.state_hook = hook
        return RE

    def _re_state(self, state):
        if self.run_id is None or self._stopped.is_set() or self.writer is None:
            return
        current = self.store.get_run(self.run_id)["state"]
        if state in _RE_PAUSED and current == RunState.RUNNING:
            self.writer.drain()  # what was measured before the pause is committed before it says paused
            self.store.set_state(self.run_id, RunState.PAUSED)
        elif state in _RE_RUNNING and current == RunState.PAUSED:
            self.store.set_state(self.run_id, RunState.RUNNING)

    # ------------------------------------------------------------------ what a user reads

    def measured_entries(self) -> set[int]:
        """Entries of the run the store holds (``brdf_scan(..., skip=...)`` to go on with it); empty before one."""
        return set() if self.run_id is None else self.store.measured_entries(self.run_id)

    def progress(self) -> dict:
        """``{"run_id", "done", "planned", "duplicates", "references", "readings_per_s", "estimate"}`` now."""
        seconds = None if self._t0 is None else (self._t_end or time.perf_counter()) - self._t0
        history = self.online.history if self.online is not None else []
        return {"run_id": self.run_id, "done": self.done, "planned": self.planned, "duplicates": self.duplicates,
                "references": self.references,
                "readings_per_s": self.session_readings / seconds if seconds else None,
                "estimate": history[-1] if history else None}

    def wait(self, timeout=None) -> AcquireResult:
        """Once the run stopped (and a completed run's final table is made): how it ended, as ``gonio acquire``.

        Raises :class:`CallbackError` when no run was followed, or when it has not stopped within ``timeout``.
        """
        if self.start_uid is None:
            raise CallbackError("no brdf_scan run reached this callback (was it subscribed to the RunEngine?)")
        if not self._stopped.wait(timeout):
            raise CallbackError(f"run {self.run_id} has not stopped within {timeout} s")
        if self._result is None:
            state = self.store.get_run(self.run_id)
            status = {"error_estimate": None, "estimated_render_psnr": None, "metrics": None, "final_path": None}
            if self.online is not None:
                if state["state"] == RunState.COMPLETED:
                    self.online.wait_final()
                else:
                    self.online.stop()
                status = self.online.status()
            seconds = (self._t_end or time.perf_counter()) - self._t0
            self._result = AcquireResult(
                run=self.run_id, state=state["state"], reason=state.get("reason"), readings=state["readings"],
                planned=state["planned"], seconds=seconds,
                readings_per_s=self.session_readings / seconds if seconds > 0 else None,
                error_estimate=status["error_estimate"], estimated_render_psnr=status["estimated_render_psnr"],
                metrics=status["metrics"], table=status["final_path"],
                method=self.online.method if self.online is not None else "fast")
        return self._result

    @property
    def result(self) -> AcquireResult:
        """:meth:`wait` without a timeout."""
        return self.wait()

    def close(self):
        """Stop the online reconstruction and the writer, and close the store if this callback opened it."""
        if self.online is not None and not self.online.done.is_set():
            self.online.stop()
        if self.writer is not None and self.writer.thread.is_alive():
            self.writer.close()
        if self._owns_store:
            self.store.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
