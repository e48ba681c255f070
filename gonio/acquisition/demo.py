"""The demo: a simulated rig measured at a sparse rate and reconstructed online, scored against the truth.

:func:`run_demo` is ``gonio demo`` without the printing.  It starts the
simulator (``gonio sim --speed 0``, :mod:`gonio.sim.launch`) for a material,
plans a sparse run on the reference rig, measures it over the serial protocol
into a SQLite store, reconstructs the table online and writes, into
``out_dir``: the store ``demo.sqlite``, the table ``NAME.binary``, a picture
``comparison.png`` against the truth and a report ``report.md``::

    from gonio.acquisition.demo import run_demo

    result = run_demo("glossy-plastic", rate=0.05, out_dir="gonio-demo")
    print(result.metrics["render_psnr"], result.readings, result.report)

The truth (the simulator's clean table) is built in the background of the
run and only scores the final table: the online reconstruction's estimates
use held-out readings, never the truth.  ``on_progress`` is called as in
:func:`gonio.acquisition.session.acquire`.  The same seed gives the same
plan, readings and table; only the timings differ from one run to the next.
"""

from __future__ import annotations

import contextlib
import functools
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from ..devices.affinity import companion_cpu, pin
from ..devices.rig_model import RigModel
from ..devices.serial_rig import SerialRig
from ..errors import one_line
from ..reconstruction.materials import UnknownMaterial, check_material, is_builtin, material_table, shipped
from ..reconstruction.metrics import metric_lines
from ..reconstruction.pictures import comparison_png
from ..reconstruction.sampling import percent
from ..sim.launch import SimulatorStartError, start_simulator, stop_simulator
from .background import background
from .engine import RunEngine
from .online import OnlineReconstruction
from .planner import make_plan
from .session import SessionError, follow_run
from .store import Store

#: Material of the demo unless told otherwise.
DEFAULT_MATERIAL = "glossy-plastic"
#: Share of the valid cells the demo plans unless told otherwise.
DEFAULT_RATE = 0.05
#: Largest simulated lamp drift per hour the demo accepts (either sign).
MAX_DRIFT = 1.0
#: The folder the demo writes to unless told otherwise.
DEFAULT_OUT = Path("gonio-demo")


def material_name(material) -> str:
    """The name a material goes by in the demo's files and lines: ``dark-red-paint`` for ``x/dark-red-paint.binary``."""
    return Path(str(material)).name.removesuffix(".binary")


@dataclass
class DemoResult:
    """What the demo measured and wrote; :meth:`as_dict` is the record ``gonio demo --json`` prints."""

    metrics: dict
    readings: int
    seconds: float
    table: str
    png: str
    report: str
    db: str
    run: int
    state: str
    planned: int
    material: str
    rate: float
    seed: int
    device: str
    acquisition_seconds: float
    readings_per_s: float
    final_reconstruction_seconds: float
    exposure_ms: float
    saturation_retries: int
    error_estimate: dict | None
    #: The online estimate of the final table's render PSNR against the truth (no truth used).
    estimated_render_psnr: float | None
    timings: dict
    command: str | None
    #: ``"auto"`` or the fixed exposure in ms; the policy's counters (pre-exposures, re-measures, exposures);
    #: the rig time the run used: the plan's move estimate + exposure and readout of every exposure taken.
    exposure: object = None
    exposures: dict | None = None
    rig_seconds: float | None = None
    #: The final table's estimate per region (``measured``, ``in_reach``, ``out_of_reach``): the PSNR were only
    #: that region's cells in error (:func:`gonio.acquisition.final_error.final_table_estimate`).
    estimate_regions: dict | None = None
    #: The final table's method: ``fast``, or ``prior`` with a learned prior.
    method: str = "fast"
    #: The online reconstruction's held-out estimates, one per version (not in the record).
    history: list = field(default_factory=list)

    def as_dict(self) -> dict:
        """The metrics, then every other field but ``history``, in order."""
        rest = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("metrics", "history")}
        return {**self.metrics, **rest}


def demo_report(record, plan_summary, history) -> str:
    """The Markdown report of a demo: its plan, acquisition, online estimates and score against the truth."""
    lines = [f"# gonio demo: {record['material']}", "",
             f"Command: `{record['command']}`", "",
             "## Plan", ""]
    lines += [f"- {key}: {value}" for key, value in plan_summary.items()]
    lines += ["", "## Acquisition", "",
              f"- device: simulator `{record['device']}` (`gonio sim --speed 0`, default noise)",
              f"- run {record['run']}: {record['state']}, {record['readings']:,} readings of "
              f"{record['planned']:,} planned, stored in `{Path(record['db']).name}`",
              f"- acquisition: {record['acquisition_seconds']:.1f} s, "
              f"{record['readings_per_s']:.0f} readings / s stored end to end",
              f"- exposure {_exposure_words(record)}; saturated readings taken again at a quarter of "
              f"the exposure: {record['saturation_retries']:,} retries",
              "", "## Online reconstruction", "",
              "Held-out error estimate (5 % of the measured cells and blocks of the cells at the edge of "
              "the reachable region kept out of each intermediate reconstruction; no ground truth used). "
              "The estimated render PSNR predicts the table's Metric 1 against the truth: the held-out "
              "residuals less the readings' own noise, extended to the unmeasured and unreachable cells "
              "(`gonio.acquisition.error_model`):", "",
              "| version | readings | held-out log RMS | held-out render-like PSNR | estimated render PSNR "
              "| seconds |",
              "|---:|---:|---:|---:|---:|---:|"]
    for h in history:
        psnr = "–" if h.get("psnr") is None else f"{h['psnr']:.2f} dB"
        err = "–" if h.get("log_rmse") is None else f"{h['log_rmse']:.4f}"
        est = "–" if h.get("estimated_render_psnr") is None else f"{h['estimated_render_psnr']:.2f} dB"
        lines.append(f"| {h['version']} | {h['readings']:,} | {err} | {psnr} | {est} | {h['seconds']:.2f} |")
    estimated = record.get("estimated_render_psnr")
    lines += ["", f"Final table from all readings: {record['final_reconstruction_seconds']:.1f} s, "
                  f"`{Path(record['table']).name}`; estimated render PSNR (no truth used): "
                  + ("–" if estimated is None else f"{estimated:.2f} dB") + "." + _region_words(record), "",
              "## Against the truth (EVALUATION.md)", ""]
    lines += [f"- {line}" for line in metric_lines(record)]
    lines += ["", f"Total: {record['seconds']:.1f} s. Picture: `{Path(record['png']).name}`.", ""]
    return "\n".join(lines)


def _region_words(record):
    """Where the final table's estimated error lies: the PSNR were only one region's cells in error."""
    regions = record.get("estimate_regions")
    if not regions:
        return ""
    words = {"measured": "the measured cells", "in_reach": "the other cells in reach",
             "out_of_reach": "the cells out of the rig's reach"}
    parts = ", ".join(f"{words[k]} " + ("no error" if v is None or v == float("inf") else f"{v:.1f} dB")
                      for k, v in regions.items() if k in words)
    return f" Were only these in error: {parts} (the lowest is where most of the error lies)."


def _exposure_words(record):
    """The exposure line of a demo report: fixed ms, or auto with what it did."""
    if record.get("exposure") != "auto":
        return f"{record['exposure_ms']:g} ms"
    counts = record.get("exposures") or {}
    rig = record.get("rig_seconds")
    return (f"auto ({counts.get('pre', 0):,} pre-exposures, {counts.get('remeasured_dark', 0):,} dark readings "
            f"taken again longer; rig time {'unknown' if rig is None else f'{rig / 3600:.2f} h'})")


class _Background:
    """Functions run on daemon threads; their results (or errors) collected by key."""

    def __init__(self):
        self.results = {}
        self.threads = {}

    def start(self, key, function, low_priority=False):
        def target():
            try:
                with (background() if low_priority else contextlib.nullcontext()):
                    self.results[key] = function()
            except BaseException as error:
                self.results[key + "_error"] = error
        thread = threading.Thread(target=target, daemon=True)
        self.threads[key] = thread
        thread.start()

    def join(self, key):
        """Wait for ``key``; its result, or raise its error."""
        self.threads[key].join()
        if key + "_error" in self.results:
            raise self.results[key + "_error"]
        return self.results[key]


def _check_material(material):
    """The table of a material file or shipped material, read and checked whole before anything starts (a shipped
    one is written into the cache, where the simulator reads it); None for a built-in."""
    if is_builtin(material):
        return None
    if shipped(material) is None and not material.endswith(".binary"):
        raise UnknownMaterial(material)
    return check_material(material)


def _prepare_out(out):
    """The demo's folder, created if needed, with the store of an earlier demo removed; the store's path."""
    if out.exists() and not out.is_dir():
        raise SessionError(f"{out}: is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    db = out / "demo.sqlite"
    for leftover in (db, out / "demo.sqlite-wal", out / "demo.sqlite-shm"):
        leftover.unlink(missing_ok=True)
    return db


def _colocated_rig(device, *, rig, cpu):
    """The run's device factory (called in the run's thread): that thread goes on the simulator's CPU."""
    pin(0, cpu)
    return SerialRig(device, rig=rig)


def run_demo(material=DEFAULT_MATERIAL, rate=DEFAULT_RATE, seed=0, exposure_ms=None, every=None,
             out_dir=DEFAULT_OUT, on_progress=None, command=None, drift=0.0, *, exposure=None,
             max_exposure_ms=None, exposure_target=None, exposure_budget=None, prior=None) -> DemoResult:
    """Measure ``material`` on a fresh simulator at ``rate`` and reconstruct it online into ``out_dir``.

    Parameters
    ----------
    material : str
        A built-in material, a shipped measured material (``merl/dark-red-paint``) or a MERL ``.binary`` file.
    rate : float
        Share of the valid cells to plan, in (0, 1].
    seed : int
        Seed of the plan's draw.
    exposure_ms : float, optional
        Exposure of a reading (default the plan's).
    exposure, max_exposure_ms, exposure_target, exposure_budget : optional
        The plan's exposure policy (:func:`~gonio.acquisition.planner.make_plan`; default auto).
    every : int, optional
        Reconstruct online every ``every`` readings (default four times per run, at least 1000 apart).
    out_dir : path
        Folder of the store, table, picture and report; created if needed.
    on_progress : callable, optional
        Called with the run's progress, as :func:`~gonio.acquisition.session.acquire` does.
    command : str, optional
        The command line to name in the report.
    drift : float
        The simulated lamp's drift per rig hour (``gonio sim --drift``), in [-1, 1].
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        Make the final table by method ``prior`` with it (default: ``fast``).

    Raises :class:`~gonio.acquisition.session.SessionError` for an unknown
    material, a simulator that does not start or a run that does not complete.
    """
    t_start = time.perf_counter()
    drift = float(drift)
    if not -MAX_DRIFT <= drift <= MAX_DRIFT:
        raise SessionError(f"drift {drift!r} per hour is out of range: give a fraction in "
                           f"[-{MAX_DRIFT:g}, {MAX_DRIFT:g}]")
    out = Path(out_dir)
    material = str(material)
    truth = _check_material(material)
    db = _prepare_out(out)
    name = material_name(material)
    table_path, png_path, report_path = out / f"{name}.binary", out / "comparison.png", out / "report.md"

    # The simulator builds its table while we plan; the truth is built in the background of the run.
    work = _Background()
    cpu = companion_cpu()  # the simulator and the run thread that talks to it share a CPU (devices/affinity.py)
    work.start("sim", lambda: start_simulator(material, "--speed", "0", "--drift", repr(drift), cpu=cpu))
    rig = RigModel.default()
    plan_options = {} if exposure_ms is None else {"exposure_ms": exposure_ms}
    plan_options.update(exposure=exposure, max_exposure_ms=max_exposure_ms, exposure_target=exposure_target,
                        exposure_budget=exposure_budget)
    try:
        plan = make_plan(rate, seed, rig=rig, **plan_options)
    except BaseException:
        with contextlib.suppress(Exception):
            stop_simulator(work.join("sim")[0])  # started alongside the plan: take it down with the plan
        raise
    try:
        proc, url = work.join("sim")
    except SimulatorStartError as error:
        raise SessionError(one_line(f"the simulator did not start: {error}")) from None
    try:
        store = Store(db)
        plan_id = store.add_plan(plan.to_dict())
        run_id = store.create_run(plan_id, url, reference=material)
        planned = len(plan)
        every = every or max(1000, -(-planned // 4))
        engine = RunEngine(store, rig=rig, device_factory=functools.partial(_colocated_rig, rig=rig, cpu=cpu))
        # a last held-out estimate at the final readings (a preview's time): the final table's estimate
        online = OnlineReconstruction(store, run_id, every=every, output=table_path,
                                      reference=lambda: work.join("truth"), prior=prior)
        online.attach(engine).start()
        work.start("truth", lambda: material_table(material) if truth is None else truth, low_priority=True)
        t_acquire = time.perf_counter()
        state = follow_run(engine, online, run_id, on_progress)
        acquisition_seconds = time.perf_counter() - t_acquire
        progress = engine.progress(run_id)
    finally:
        stop_simulator(proc)
    if state != "completed":
        online.stop()
        raise SessionError(f"the demo run ended {state}: {store.get_run(run_id).get('reason')}")
    t_final = time.perf_counter()
    table = online.wait_final()
    t_picture = time.perf_counter()
    metrics = online.metrics
    title = (f"{name}: online {online.method} reconstruction, {percent(rate)} plan "
             f"({progress['done']:,} readings from the simulated rig)")
    comparison_png(work.join("truth"), table, png_path, metrics=metrics, title=title)
    seconds = time.perf_counter() - t_start
    timings = {"setup": t_acquire - t_start, "acquisition": acquisition_seconds,
               "final_reconstruction": t_picture - t_final, "picture": time.perf_counter() - t_picture}
    result = DemoResult(
        metrics=metrics, readings=progress["done"], seconds=seconds, table=str(table_path), png=str(png_path),
        report=str(report_path), db=str(db), run=run_id, state=state, planned=planned, material=name, rate=rate,
        seed=seed, device=url, acquisition_seconds=acquisition_seconds,
        readings_per_s=progress["session_readings"] / acquisition_seconds,
        final_reconstruction_seconds=online.final_seconds, exposure_ms=plan.exposure_ms,
        saturation_retries=progress["saturation_retries"], exposure=plan.exposure or plan.exposure_ms,
        exposures=progress.get("exposures"), rig_seconds=_rig_seconds(plan, progress.get("exposures")),
        error_estimate=(online.history or [None])[-1], estimated_render_psnr=online.estimated_render_psnr,
        estimate_regions=online.estimate_regions,
        timings=timings, command=command, history=online.history, method=online.method)
    plan_summary = plan.summary() if hasattr(plan, "summary") else {"entries": planned}
    report_path.write_text(demo_report(result.as_dict(), plan_summary, online.history), encoding="utf-8")
    return result


def _rig_seconds(plan, exposures):
    """The plan's move estimate plus the exposure and readout time of every exposure the run took."""
    if not exposures:
        return None
    return float(plan.travel_saved["planned_seconds"]) + float(exposures["exposure_seconds"])


__all__ = ["DemoResult", "demo_report", "material_name", "run_demo"]
