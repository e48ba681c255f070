"""Measure a plan on a rig from start to end: store, engine and online reconstruction together.

:func:`acquire` is the whole of ``gonio acquire`` without the printing: it
creates a run of a plan in a store (or goes on with a run of it), drives the
:class:`~gonio.acquisition.engine.RunEngine` with an
:class:`~gonio.acquisition.online.OnlineReconstruction` attached, follows
the run to its end and collects what happened::

    from gonio.acquisition.plan import Plan
    from gonio.acquisition.session import acquire
    from gonio.acquisition.store import Store

    result = acquire(Store("runs.sqlite"), "socket://127.0.0.1:5000", plan=Plan.load("plan.json"),
                     output="table.binary", on_progress=lambda p: print(p["done"], "of", p["planned"]))
    print(result.state, result.readings, result.table)

``on_progress`` is called once when the run has started and then about four
times a second with the engine's progress of the run (``planned``, ``done``,
``readings_per_s``, ...) and ``estimate``, the online reconstruction's last
held-out error estimate (``None`` before the first).  Ctrl-C
(``KeyboardInterrupt``) pauses the run before it propagates; the run goes on
later with ``acquire(store, device, run_id=ID)``.  A run that ends other than
``completed`` is returned, not raised: ``result.state`` and ``result.reason``
say how it ended.

:class:`AcquireSession` is the same in two steps, for a caller that needs the
run's id before the run starts (to tell a user how to go on after Ctrl-C).
The demo (:mod:`gonio.acquisition.demo`) uses :func:`follow_run` too.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from ..errors import GonioError
from ..reconstruction.materials import check_material
from .engine import RunEngine
from .online import OnlineReconstruction
from .plan_file import MAX_EXPOSURE_MS
from .store import NotFound

#: Readings between two online reconstructions, unless the caller says otherwise.
DEFAULT_EVERY = 5000
#: Seconds between two progress reports.
POLL_SECONDS = 0.25


class SessionError(GonioError, RuntimeError):
    """An acquisition session cannot be done as asked; the message says what and why."""


@dataclass
class AcquireResult:
    """How a run ended: the fields of ``gonio acquire --json``, in its order (:meth:`as_dict`)."""

    run: int
    state: str
    reason: str | None
    readings: int
    planned: int
    seconds: float
    readings_per_s: float | None
    error_estimate: dict | None
    #: The online estimate of the final table's render PSNR against the truth (no truth used); None if not made.
    estimated_render_psnr: float | None
    metrics: dict | None
    table: str | None
    #: The final table's method: ``fast``, or ``prior`` with a learned prior.
    method: str = "fast"
    #: The final table's estimate per region (``measured``, ``in_reach``, ``out_of_reach``): the PSNR were only
    #: that region's cells in error.
    estimate_regions: dict | None = None

    @property
    def completed(self) -> bool:
        return self.state == "completed"

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def progress_report(engine, online, run_id) -> dict:
    """What ``on_progress`` receives: the engine's progress of the run and the last held-out ``estimate``."""
    progress = dict(engine.progress(run_id))
    progress["estimate"] = (online.history or [None])[-1] if online is not None else None
    return progress


def follow_run(engine, online, run_id, on_progress=None, poll=POLL_SECONDS) -> str:
    """Start the run, report its progress until it stops or pauses, and return its state.

    On Ctrl-C (``KeyboardInterrupt``) the run is paused, then the interruption propagates.
    """
    engine.start(run_id)
    try:
        if on_progress is not None:
            on_progress(progress_report(engine, online, run_id))
        while True:
            state = engine.wait(run_id, timeout=poll)
            if on_progress is not None:
                on_progress(progress_report(engine, online, run_id))
            if not engine.is_active(run_id) or state == "paused":
                return state
    except KeyboardInterrupt:
        if engine.is_active(run_id):
            try:
                engine.pause(run_id, timeout=10.0)
            except Exception:
                pass
        raise


class AcquireSession:
    """A run of ``plan`` on ``device_url`` in ``store`` (or the existing run ``run_id``), ready to :meth:`run`.

    Parameters
    ----------
    store : Store
        The sample store; runs a dead process left running are marked interrupted first.
    device_url : str
        The rig's port: ``socket://HOST:PORT``, ``/dev/ttyUSB0``, a pty path.
    plan : Plan, optional
        The plan of a new run.  Give either ``plan`` or ``run_id``.
    run_id : int, optional
        A run of the store to go on with (paused, failed or interrupted).
    exposure_ms : float, optional
        Exposure of a reading and of the lamp reference (default: the plan's); new runs only.
    exposure_options : dict, optional
        Run options of the exposure policy (``exposure`` ``"auto"``, ``max_exposure_ms``,
        ``exposure_target``: :mod:`gonio.acquisition.exposure`); new runs only, checked by the store.
    every : int
        Reconstruct online every ``every`` readings.
    reference : str, optional
        Ground truth to score the final table against (a built-in or shipped material, or a table file),
        checked whole before anything is stored or measured (the run's own reference too, when
        going on with a run): a bad one is a :class:`~gonio.reconstruction.merl.MerlFormatError`
        or :class:`~gonio.reconstruction.materials.UnknownMaterial` now, not after the run.
    output : path, optional
        Where to write the final table (MERL ``.binary``).
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        Make the final table by method ``prior`` with it (default: ``fast``).
    device_factory : callable, optional
        ``device_factory(device)`` -> the run's unconnected Device (default a
        SerialRig on the URL; :func:`gonio.devices.ophyd_rig.device_factory`
        also opens ``ophyd:RIG.toml`` rigs).
    rig : RigModel, optional
        The engine's rig (its sensor gives the readings' sigma when the plan embeds none).
    """

    def __init__(self, store, device_url, plan=None, run_id=None, *, exposure_ms=None, every=DEFAULT_EVERY,
                 reference=None, output=None, exposure_options=None, prior=None, device_factory=None, rig=None):
        if (plan is None) == (run_id is None):
            raise SessionError("give either a plan (a new run) or a run id (go on with one)")
        if exposure_ms is not None and not (isinstance(exposure_ms, (int, float)) and not isinstance(exposure_ms, bool)
                                            and 0 < exposure_ms <= MAX_EXPOSURE_MS):
            raise SessionError(f"exposure {exposure_ms!r} ms is not a number > 0 and at most {MAX_EXPOSURE_MS:g}")
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise SessionError(f"every {every!r} is not a number of readings >= 1")
        if reference is not None:
            check_material(reference, "reference")  # now, not after the whole run
        self.store = store
        self.device_url = device_url
        self.every = every
        self.reference = reference
        self.output = output
        self.prior = prior
        self.device_factory = device_factory
        self.rig = rig
        store.mark_interrupted()
        if run_id is None:
            options = {} if exposure_ms is None else {"exposure_ms": exposure_ms}
            options.update(exposure_options or {})
            plan_id = store.add_plan(plan.to_dict())
            run_id = store.create_run(plan_id, device_url, reference=reference, options=options)
        else:
            try:
                run = store.get_run(run_id)
            except NotFound as error:
                raise NotFound(f"{store.path}: {error}") from None
            if reference is None and run.get("reference"):
                check_material(run["reference"], f"run {run_id}'s reference")
        self.run_id = run_id

    def run(self, on_progress=None) -> AcquireResult:
        """Measure the run to its end (or a pause), reconstructing online; how it ended."""
        store, run_id = self.store, self.run_id
        engine = RunEngine(store, device_factory=self.device_factory, rig=self.rig)
        online = OnlineReconstruction(store, run_id, every=self.every, output=self.output,
                                      reference=self.reference, prior=self.prior).attach(engine).start()
        t0 = time.perf_counter()
        try:
            state = follow_run(engine, online, run_id, on_progress)
        except BaseException:
            online.stop()
            raise
        seconds = time.perf_counter() - t0
        progress = engine.progress(run_id)
        if state == "completed":
            online.wait_final()
        else:
            online.stop()
        run = store.get_run(run_id)
        status = online.status()
        return AcquireResult(
            run=run_id, state=state, reason=run.get("reason"), readings=progress["done"],
            planned=progress["planned"], seconds=seconds,
            readings_per_s=progress["session_readings"] / seconds if seconds > 0 else None,
            error_estimate=status["error_estimate"], estimated_render_psnr=status["estimated_render_psnr"],
            metrics=status["metrics"], table=status["final_path"], method=online.method,
            estimate_regions=status["estimate_regions"])


def acquire(store, device_url, plan=None, run_id=None, *, exposure_ms=None, every=DEFAULT_EVERY, reference=None,
            output=None, on_progress=None) -> AcquireResult:
    """Measure ``plan`` (a new run) or go on with run ``run_id``; see :class:`AcquireSession`."""
    session = AcquireSession(store, device_url, plan, run_id, exposure_ms=exposure_ms, every=every,
                             reference=reference, output=output)
    return session.run(on_progress)


__all__ = ["AcquireResult", "AcquireSession", "SessionError", "acquire", "follow_run", "progress_report"]
