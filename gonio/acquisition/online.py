"""Online reconstruction: a table estimate that improves while a run measures.

::

    online = OnlineReconstruction(store, run_id, every=5000, output="table.binary").attach(engine)
    online.start()                 # a worker thread; acquisition never waits for it
    engine.start(run_id)
    ...
    online.current()               # {"version", "readings", "table", ...} of the latest estimate
    online.history                 # the held-out error estimate of every version
    online.wait_final()            # the final table, once the run completed

A worker thread watches the run in the store (woken by the engine's reading
events when attached, polling ``store.reading_count`` otherwise, so it also
follows a run another process measures) and re-runs the ``fast``
reconstruction every ``every`` new readings, and once more when the run
completes.  Neither the engine nor an API request waits for it: they read
the latest finished estimate.

The worker ends with its run, whatever the end: after the final table of a
completed run; at once when the run is failed, interrupted or aborted (and
no thread of the attached engine still holds it; a failed or interrupted run
the attached engine has not started yet is waited for: a worker may be
started just before the run is resumed); at :meth:`stop` (and at the interpreter's exit:
:mod:`gonio.acquisition.online_exit`).  On its way out it lets go of the engine's events and of its thread's
store connection.  A failed or interrupted run that is resumed gets a worker
again: :meth:`OnlineReconstruction.renew` keeps one that has not ended yet
going (False once it has: then make a new one), as the service does on
every start and resume.

**Held-out error estimate** (no ground truth needed): a fixed random share (``holdout``, 5 %) of the cells, the same
in every version whatever the order of the readings, and blocks of the cells at the edge of the reachable region
are kept out of the intermediate reconstructions and scored against their readings (:mod:`.holdout`). Their
residuals, less the readings' own noise, give each version's ``estimated_render_psnr``, the predicted Metric 1
against the truth, unmeasured and unreachable cells included (:mod:`.error_model`); the final table's comes from
the last version's residual maps, its change since that version and the prior's disagreement with ``fast`` out of
reach (:mod:`.final_error`). Each version is stored as an event ``estimate``, the final table as an event
``reconstruction`` (with its method, prior and noise, for its provenance record). Readings are corrected for lamp
drift (:mod:`.drift`) before every reconstruction; a lamp out of range is an event ``lamp``, once.

Held-out readings still go into every published table (written over the estimate at their cells); the
**final** table is a fresh cold reconstruction from all readings, each weighed by its ``sigma`` (``fast``, or
``prior`` with a prior), after a last held-out estimate, written as MERL ``.binary`` when ``output`` is given and
scored with :func:`gonio.reconstruction.metrics.evaluate` when a reference is known (``reference=`` or the run's).

**Cost**: an intermediate reconstruction is a *preview*, the cold ``fast`` solve cut to :data:`PREVIEW_SETTINGS`
(fewer iterations), and while the run is still measuring it runs on one core and at a lower priority in a
worker process (:mod:`gonio.acquisition.preview_worker`), without the blind region's coarse fill, leaving the
rest of the CPU and the whole GIL to the acquisition and the service (why previews are cold solves:
docs/reconstruction.md).

The held-out cells lie where readings are, so with a tour-ordered plan an early version is scored on the part
of the table measured so far; the cells the rig cannot reach are never measured, only extrapolated to.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from ..jsonable import jsonable
from ..reconstruction.geometry import geometric_valid_mask
from ..reconstruction.prior_store import describe as describe_prior
from ..reconstruction.readings import combine_readings
from ..reconstruction.reconstruct import reconstruct, table_from_log
from .drift import correct_drift, lamp_check
from .error_model import edge_band, residual_variance, run_reach, table_psnr_estimate
from .final_error import final_table_estimate, held_out_squares
from .holdout import held_out, held_out_blocks, held_out_error
from .online_exit import report_failure, watch
from .preview_worker import BACKGROUND_PREVIEW_SETTINGS, PREVIEW_SETTINGS, solve_in_background, solve_preview
from .states import EventKind, RunState

__all__ = ["DEFAULT_EVERY", "DEFAULT_HOLDOUT", "MIN_READINGS", "OnlineReconstruction", "POLL_INTERVAL",
           "PREVIEW_SETTINGS"]

log = logging.getLogger(__name__)

#: Re-run the reconstruction after this many new readings.
DEFAULT_EVERY = 5000
#: Share of the cells held out of the intermediate reconstructions.
DEFAULT_HOLDOUT = 0.05
#: No estimate before this many readings.
MIN_READINGS = 100
#: Share of the grid blocks whose cells at the edge of the reachable region are held out (extrapolation).
DEFAULT_EDGE_SHARE = 0.4
#: Seconds between looks at the store when nothing woke the worker.
POLL_INTERVAL = 0.5
#: A run in these states gets no more readings unless it is resumed: the worker ends without a final table.
_STATES_WITHOUT_MORE = (RunState.ABORTED, RunState.FAILED, RunState.INTERRUPTED)


class OnlineReconstruction:
    """Re-runs the reconstruction of a run as its readings arrive, in a worker thread.

    The worker ends after the final table of a completed run, when the run
    is failed, interrupted or aborted, or at :meth:`stop`; it keeps
    watching a created, running or paused run.  A resumed run needs a
    worker again: :meth:`renew` (or a new one).  ``update()`` and
    ``finish()`` can also be called directly (without :meth:`start`).

    Parameters
    ----------
    store : gonio.acquisition.store.Store
    run_id
    every : int
        Readings between two intermediate reconstructions.
    holdout : float
        Share of the cells kept out of the intermediate reconstructions for
        the error estimate (0: no estimate).
    seed : int
        Seed of the held-out choice.
    reference : table ``(90, 90, 180, 3)``, str, Path or callable, optional
        Ground truth to score the final table against (a built-in or shipped
        material's name, a MERL file, or a function returning the table, called when
        the final table is scored); default the run's ``reference``, if any.
    output : path, optional
        Where the final table is written (MERL ``.binary``).
    noise : float
        Declared relative noise of a reading for the final reconstruction
        (0: measured cells keep their readings).
    one_core : bool
        Run intermediate reconstructions in the background while the run
        measures: in a worker process on one core, at a lower priority (``nice`` + 10).
    final_estimate : bool
        Make a last held-out estimate at the final number of readings
        before the final table (a preview reconstruction's time more).
    track_reference : bool
        Also score every intermediate version against the reference (about a
        second each; for tests and benchmarks).
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        The final table is then made by method ``prior`` (previews: ``fast``).
    """

    def __init__(self, store, run_id, *, every=DEFAULT_EVERY, holdout=DEFAULT_HOLDOUT, seed=0, reference=None,
                 output=None, noise=0.0, one_core=True, final_estimate=True, track_reference=False,
                 min_readings=MIN_READINGS, poll_interval=POLL_INTERVAL, record_events=True, prior=None):
        if every < 1:
            raise ValueError(f"every {every!r} must be at least 1 reading")
        if not 0 <= holdout < 0.5:
            raise ValueError(f"holdout {holdout!r} must be a share in [0, 0.5)")
        self.store = store
        self.run_id = run_id
        self.every = int(every)
        self.holdout = float(holdout)
        self.seed = int(seed)
        self.output = None if output is None else Path(output)
        self.noise = float(noise)
        self.one_core = bool(one_core)
        self.final_estimate = bool(final_estimate)
        self.track_reference = bool(track_reference)
        self.min_readings = int(min_readings)
        self.poll_interval = float(poll_interval)
        self.record_events = bool(record_events)
        self.prior, self.method = prior, "fast" if prior is None else "prior"
        self._reference_source = reference
        lazy = reference is None or callable(reference) or isinstance(reference, (str, Path))
        self._reference = None if lazy else np.asarray(reference)
        self._valid_mask = None  # computed when first needed: a failed run without readings never needs it
        self._reach_mask = None
        self._lamp_flagged = False
        self.estimated_render_psnr, self.estimate_regions, self._residuals = None, None, {}  # last held-out squares
        self._condition = threading.Condition()
        self._woken = False
        self._stop = False
        self._renewed = False  # renew() was called since the worker last read the run's state
        self._ended = False  # the worker has decided to end: renew() is too late
        self._thread = None
        self._lock = threading.Lock()
        self._table = None
        self._version = 0
        self._readings_in_estimate, self._history, self._full_preview = 0, [], False  # full: with the blind fill
        self.final_table = None
        self.final_path = None
        self.metrics = None
        self.final_seconds = None
        self.error = None
        self.done = threading.Event()
        self._engine = None

    # ------------------------------------------------------------------ wiring

    def attach(self, engine):
        """Be woken by ``engine``'s events of this run (instead of waiting for the next poll)."""
        self._engine = engine
        engine.add_listener(self._on_event)
        return self

    def detach(self):
        """No more of the engine's events (the worker does it when it ends)."""
        engine, self._engine = self._engine, None
        if engine is not None:
            engine.remove_listener(self._on_event)

    def _on_event(self, event):
        if event.get("run_id") != self.run_id:
            return
        if event.get("kind") == EventKind.READING:
            done = event.get("done", 0)
            if done - self._readings_in_estimate < self.every:
                return
        self.wake()

    def wake(self):
        with self._condition:
            self._woken = True
            self._condition.notify_all()

    def start(self):
        """Start the worker thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("the online reconstruction is already started")
        self._thread = threading.Thread(target=self._loop, name=f"gonio-online-{self.run_id}", daemon=True)
        self._thread.start()
        watch(self)
        return self

    def renew(self):
        """Keep the worker going for a run that was resumed; False if it has ended (make a new one then).

        Call it after the run is running again: a worker that read the
        run's state as failed or interrupted before the resume then looks
        again instead of ending.
        """
        with self._condition:
            if self._thread is None or self._ended or self._stop or self.done.is_set():
                return False
            self._renewed = self._woken = True
            self._condition.notify_all()
            return True

    def stop(self, timeout=None):
        """Stop the worker (after the reconstruction in progress)."""
        with self._condition:
            self._stop = True
            self._condition.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
        self.detach()

    def wait_final(self, timeout=None):
        """Wait for the final table (the run completed and was reconstructed).

        None on timeout, or when the run was failed, interrupted or aborted
        (the worker then ends without a final table).  Re-raises an error of the worker.
        """
        self.done.wait(timeout)
        if self.error is not None:
            raise self.error
        return self.final_table

    # ------------------------------------------------------------------ what it exposes

    @property
    def version(self):
        """Number of estimates published so far (0: none yet)."""
        return self._version

    @property
    def estimate(self):
        """The latest table estimate ``(90, 90, 180, 3)`` (read only), or None."""
        return self._table

    def current(self):
        """``{"version", "readings", "table", "final"}`` of the latest estimate (table None before one)."""
        with self._lock:
            return {"version": self._version, "readings": self._readings_in_estimate, "table": self._table,
                    "final": self.final_table is not None}

    @property
    def history(self):
        """One dict per intermediate version: ``version, readings, training, held_out, log_rmse, psnr,
        seconds, time`` (the three metrics against the reference under ``reference`` when
        tracking one; ``final_version`` on the last one once the final table is out)."""
        with self._lock:
            return [dict(h) for h in self._history]

    def status(self):
        """A JSON-able summary (no table): for the API and the CLI."""
        with self._lock:
            last = dict(self._history[-1]) if self._history else None
            return {"run_id": self.run_id, "version": self._version, "readings": self._readings_in_estimate,
                    "error_estimate": last, "final": self.final_table is not None,
                    "final_path": None if self.final_path is None else str(self.final_path),
                    "metrics": self.metrics, "estimated_render_psnr": self.estimated_render_psnr,
                    "estimate_regions": self.estimate_regions,
                    "error": None if self.error is None else str(self.error)}

    # ------------------------------------------------------------------ the worker

    @property
    def _valid(self):
        if self._valid_mask is None:
            self._valid_mask = geometric_valid_mask()
        return self._valid_mask

    def _loop(self):
        try:
            while True:
                with self._condition:
                    if not self._stop and not self._woken:
                        self._condition.wait(self.poll_interval)
                    self._woken = self._renewed = False
                    if self._stop:
                        return
                run = self.store.get_run(self.run_id)
                state = run["state"] if run else None
                count = self.store.reading_count(self.run_id)
                if state == RunState.COMPLETED:
                    self.finish()
                    return
                if state in _STATES_WITHOUT_MORE and self._may_end(state):
                    return
                if count - self._readings_in_estimate >= self.every and count >= self.min_readings:
                    self.update(one_core=self.one_core and state == RunState.RUNNING)
        except BaseException as error:  # reported by wait_final / status
            report_failure(self.run_id)
            self.error = error
        finally:
            self._let_go()
            self.done.set()

    def _may_end(self, state):
        """The run gets no more readings: end, unless it was renewed since (or its engine thread goes on).

        Attached to an engine that has not started a failed or interrupted
        run yet, the worker waits for it: it was started before a resume.
        """
        engine = self._engine
        if engine is not None and state != RunState.ABORTED and not engine.has_run(self.run_id):
            return False
        if engine is not None and engine.is_active(self.run_id):
            if engine.state(self.run_id) not in _STATES_WITHOUT_MORE:
                return False  # resumed: a thread of the engine runs it again
            engine.wait(self.run_id, timeout=self.poll_interval)  # its thread is letting go of the device
            if engine.is_active(self.run_id):
                return False  # resumed meanwhile (or slow to end): look again
        with self._condition:
            if self._renewed:
                return False
            self._ended = True
            return True

    def _let_go(self):
        """The worker is ending: no more engine events, and its thread's store connection is closed."""
        with self._condition:
            self._ended = True
        self.detach()
        try:
            self.store.release_thread()
        except Exception:
            log.exception("could not close the store connection of run %s's online reconstruction", self.run_id)

    @property
    def _reach(self):
        if self._reach_mask is None:
            self._reach_mask = run_reach(self.store, self.run_id)
        return self._reach_mask

    def _load(self):
        """``(cells, values, sigma or None, count)``: the run's readings, lamp drift corrected, once per cell."""
        arrays = self.store.reading_arrays(self.run_id)
        calibrations = self.store.calibrations(self.run_id)
        reflectance, sigma = correct_drift(arrays, calibrations)
        problem = None if self._lamp_flagged else lamp_check(calibrations)
        if problem is not None:
            self._lamp_flagged = True
            log.warning("run %s: %s", self.run_id, problem["message"])
            self._record(EventKind.LAMP, problem)
        cells, values, sigma = combine_readings(arrays["cells"], reflectance, sigma)
        inside = self._valid.reshape(-1)[cells]
        if sigma is not None:
            sigma = sigma[inside]
        return cells[inside], values[inside], sigma, int(np.asarray(arrays["cells"]).size)

    def _solve(self, cells, values, sigma=None):
        """``(log estimate (3, *GRID), eps)`` of a preview fast reconstruction from these readings."""
        return solve_preview(cells, values, PREVIEW_SETTINGS, sigma=sigma)

    def _reference_table(self):
        if self._reference is not None:
            return self._reference
        source = self._reference_source
        if callable(source):
            table = source()
            self._reference = None if table is None else np.asarray(table)
            return self._reference
        if source is None:
            run = self.store.get_run(self.run_id) or {}
            source = run.get("reference")
        if not source:
            return None
        from ..reconstruction.materials import load_material
        self._reference = load_material(str(source))
        return self._reference

    def update(self, one_core=False):
        """One intermediate reconstruction from the readings stored now (also callable directly)."""
        t0 = time.perf_counter()
        cells, values, sigma, count = self._load()
        if cells.size < 2:
            return None
        out = held_out(cells, self.holdout, self.seed)
        edge = np.zeros_like(out)
        if self.holdout > 0:
            edge = ~out & edge_band(self._reach).reshape(-1)[cells] & held_out_blocks(
                cells, DEFAULT_EDGE_SHARE, self.seed + 1)
        if (out | edge).all() or not out.any():
            out = edge = np.zeros_like(out)
        train = ~(out | edge)
        train_cells, train_values = cells[train], values[train]
        train_sigma = None if sigma is None else sigma[train]
        if one_core:
            estimate, eps = solve_in_background(train_cells, train_values, BACKGROUND_PREVIEW_SETTINGS, train_sigma)
        else:
            estimate, eps = self._solve(train_cells, train_values, train_sigma)
        log_rmse, psnr = held_out_error(estimate, eps, cells[out], values[out])
        def part(mask):
            return residual_variance(estimate, eps, cells[mask], values[mask], None if sigma is None else sigma[mask])
        self._residuals = held_out_squares(estimate, eps, cells, values, sigma, {"interpolation": out,
                                                                                 "extrapolation": edge})
        table = table_from_log(estimate, eps, self._valid, cells, values)
        table.setflags(write=False)
        record = {"readings": count, "training": int(train_cells.size), "held_out": int(out.sum()),
                  "edge_held_out": int(edge.sum()), "log_rmse": log_rmse, "psnr": psnr,
                  "interpolation": part(out), "extrapolation": part(edge)}
        record["estimated_render_psnr"] = table_psnr_estimate(table, cells, values, sigma, self._reach, record)
        record.update(seconds=time.perf_counter() - t0, time=time.time())
        if self.track_reference:
            reference = self._reference_table()
            if reference is not None:
                from ..reconstruction.metrics import evaluate

                record["reference"] = evaluate(reference, table)  # the true figures, beside the estimate
        with self._lock:
            self._version += 1
            record["version"] = self._version
            self._table, self._full_preview = table, not one_core
            self._readings_in_estimate = count
            self._history.append(record)
        self._record(EventKind.ESTIMATE, record)
        return record

    def finish(self):
        """The final table from all readings (after a last held-out estimate); writes and scores it."""
        cells, values, sigma, count = self._load()
        if self.final_estimate and (count > self._readings_in_estimate or not self._full_preview):
            if self.holdout > 0 and cells.size >= 2:
                self.update()
        t0, details = time.perf_counter(), {}
        table = reconstruct(cells, values, method=self.method, noise=self.noise, sigma=sigma, prior=self.prior,
                            details=details, reach=self._reach)
        self.final_seconds = time.perf_counter() - t0
        table.setflags(write=False)
        last = self.history[-1] if self._history else {}
        figures = final_table_estimate(table, self._table if self._history else None, cells, values, sigma,
                                       self._reach, self._residuals, details) or {}
        estimated = figures["render_psnr"] if figures else table_psnr_estimate(table, cells, values, sigma,
                                                                               self._reach, last, self.method)
        metrics = None
        reference = self._reference_table()
        if reference is not None:
            from ..reconstruction.metrics import evaluate

            metrics = evaluate(reference, table)
        path = None
        if self.output is not None:
            from ..reconstruction.merl import write_merl

            write_merl(self.output, table)
            path = self.output
        with self._lock:
            self._version += 1
            self._table = table
            self.final_table = table
            self.final_path = path
            self.metrics = metrics
            self.estimated_render_psnr, self.estimate_regions = estimated, figures.get("regions")
            self._readings_in_estimate = count
            if self._history:
                self._history[-1]["final_version"] = self._version
        self._record(EventKind.RECONSTRUCTION, {"version": self._version, "readings": count, "noise": self.noise,
                                        "seconds": self.final_seconds, "method": self.method, "prior": None
                                        if self.prior is None else describe_prior(self.prior),  # for provenance
                                        "path": None if path is None else str(path), "metrics": metrics,
                                        "estimated_render_psnr": estimated,
                                        "estimate_regions": figures.get("regions")})
        return table

    def _record(self, kind, data):
        if not self.record_events:
            return
        try:
            self.store.add_event(self.run_id, kind, jsonable(data))
        except Exception:
            log.exception("could not store the %s event of run %s", kind, self.run_id)
