"""``gonio acquire`` and ``gonio demo``: measure a plan on a rig, reconstructing online.

The flows live in the library (:func:`gonio.acquisition.session.acquire`,
:func:`gonio.acquisition.demo.run_demo`); these commands parse the options,
follow the run on a progress bar (:class:`RunBar`: tqdm on stderr, only when
it is a terminal) and print the outcome.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..bench import common
from ..reconstruction.sampling import percent
from . import options
from .options import JSON_NOTE, UsageError, check_output, print_json, print_metrics


class RunBar:
    """A run's readings on a tqdm bar with the live held-out error estimate: an ``on_progress`` callback.

    The bar appears at the first report (the run's total and the readings
    already done are known then) and goes at :meth:`close`.
    """

    def __init__(self, desc):
        self.desc = desc
        self.bar = None

    def __call__(self, progress):
        if self.bar is None:
            self.bar = common.progress_bar(total=progress["planned"], initial=progress["done"], desc=self.desc,
                                           unit="reading", leave=False)
        self.bar.update(progress["done"] - self.bar.n)
        last = progress.get("estimate")
        postfix = {}
        if progress["readings_per_s"]:
            postfix["rate"] = f"{progress['readings_per_s']:.0f}/s"
        if last and last.get("log_rmse") is not None:
            psnr = last.get("estimated_render_psnr")
            postfix["held-out"] = (f"{last['log_rmse']:.3f} log"
                                   + (f", est. {psnr:.1f} dB render" if psnr is not None else "")
                                   + f" (v{last['version']})")
        if postfix:
            self.bar.set_postfix(postfix, refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _sidecar(db, run_id, table):
    """Write the provenance record of the run's table beside it (``TABLE.provenance.json``); its path."""
    from ..export.provenance import write_run_sidecar

    return write_run_sidecar(db, run_id, table)


# --------------------------------------------------------------------------- acquire


def add_acquire(sub):
    from ..acquisition.estimate import DEFAULT_EXPOSURE_MS

    p = sub.add_parser("acquire", help="measure a plan on a rig, reconstructing online",
                       description="Run a plan on a rig (SerialRig, protocol v1) into a SQLite sample store, "
                                   "with an online reconstruction and its held-out error estimate on the "
                                   "progress bar. Ctrl-C pauses the run; --run ID goes on with it later, at "
                                   "its first unmeasured entry.")
    p.add_argument("--device", required=True, metavar="URL",
                   help="the rig's port: socket://HOST:PORT, rfc2217://HOST:PORT, /dev/ttyUSB0, a pty path; or "
                        "ophyd:RIG.toml, a rig driven through ophyd-async devices that the rig file's [ophyd] "
                        "table names (needs gonio[bluesky]; docs/bluesky.md)")
    p.add_argument("--plan", type=Path, metavar="PLAN.json", help="the plan to measure (gonio plan)")
    p.add_argument("--db", type=Path, required=True, metavar="FILE", help="SQLite sample store (created if new)")
    p.add_argument("--run", type=options.positive_int, metavar="ID",
                   help="go on with this run of the store (paused, failed or interrupted) instead of a new one")
    options.add_exposure_options(p, None, "a fixed one is the lamp reference's too; default: the plan's, "
                                          f"{DEFAULT_EXPOSURE_MS:g} ms for a plan that names none")
    p.add_argument("--every", type=options.positive_int, default=5000, metavar="K",
                   help="reconstruct online every K readings (default 5000)")
    p.add_argument("--reference", metavar="NAME|PATH.binary",
                   help="ground truth to score the final table against (a built-in or shipped material, e.g. "
                        "merl/dark-red-paint, or a table)")
    options.add_method_options(p)
    p.add_argument("-o", "--output", metavar="TABLE.binary",
                   help="write the final table (MERL .binary) and its provenance record TABLE.binary.provenance.json")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: run, state, readings, seconds, readings_per_s, error "
                        "estimate, metrics (with --reference), table, provenance")
    p.set_defaults(func=cmd_acquire)


def cmd_acquire(args):
    from ..acquisition.engine import favour_run_threads
    from ..acquisition.plan import Plan
    from ..acquisition.session import AcquireSession
    from ..acquisition.store import Store
    from ..devices.ophyd_config import is_ophyd_device, load_ophyd_config, ophyd_device, require_bluesky
    from ..devices.ophyd_rig import device_factory
    from ..devices.urls import check_device_url

    factory = rig = None
    device = args.device
    if is_ophyd_device(device):  # the CLI only: the API never takes a device that names code to import
        require_bluesky()
        device = ophyd_device(device)  # ophyd:/absolute/RIG.toml, checked: a run resumes from any folder
        factory, rig = device_factory(), load_ophyd_config(device.partition(":")[2]).rig
    else:
        check_device_url(device, allow_test_schemes=True)  # before the store is touched: a typo costs nothing
    check_output(args.output)
    if (args.plan is None) == (args.run is None):
        raise UsageError("give either --plan PLAN.json (a new run) or --run ID (go on with one)")
    plan = Plan.load(args.plan) if args.plan is not None else None
    exposure = options.exposure_arguments(args)
    fixed = exposure.pop("exposure") if exposure["exposure"] != "auto" else None
    auto = {key: value for key, value in exposure.items() if value is not None}
    if args.run is not None and auto:
        raise UsageError("--exposure auto, --max-exposure-ms and --exposure-target are for a new run (--plan), "
                         "not --run (a run keeps its exposure policy)")
    prior = options.method_prior(args)
    favour_run_threads()
    session = AcquireSession(Store(args.db), device, plan, args.run, exposure_ms=fixed,
                             exposure_options=auto or None, every=args.every, reference=args.reference,
                             output=args.output, prior=prior, device_factory=factory, rig=rig)
    run_id = session.run_id
    try:
        with RunBar(f"run {run_id}") as bar:
            result = session.run(on_progress=bar)
    except KeyboardInterrupt:
        print(f"{options.PROG}: run {run_id} paused; go on with: gonio acquire --device {args.device} "
              f"--db {args.db} --run {run_id}", file=sys.stderr)
        raise
    sidecar = _sidecar(args.db, run_id, result.table) if result.completed and result.table else None
    if args.json:
        print_json({**result.as_dict(), "provenance": None if sidecar is None else str(sidecar)})
    else:
        print(f"run {run_id}: {result.state}, {result.readings:,} of {result.planned:,} readings in "
              f"{result.seconds:.1f} s")
        if result.reason:
            print(f"  reason: {result.reason}")
        last = result.error_estimate
        if last and last.get("log_rmse") is not None:
            print(f"held-out log error {last['log_rmse']:.4f} at {last['readings']:,} readings")
        if result.estimated_render_psnr is not None:
            print(f"estimated render PSNR of the final table (no truth used): {result.estimated_render_psnr:.2f} dB")
        if result.metrics:
            print_metrics(result.metrics)
        if result.table:
            print(f"wrote {result.table}")
            print(f"wrote {sidecar}")
    if not result.completed:
        raise UsageError(f"run {run_id} ended {result.state}" + (f": {result.reason}" if result.reason else ""))


# --------------------------------------------------------------------------- demo


def add_demo(sub):

    p = sub.add_parser("demo", help="the main job: measure a simulated rig at 5 %% and reconstruct it online",
                       description="Start the simulator (gonio sim --speed 0) for a material, plan a sparse "
                                   "run, measure it over the serial protocol into a SQLite store, reconstruct "
                                   "the table online and write the table, its provenance record, a comparison "
                                   "picture against the truth and a report to --out; print the metrics against "
                                   "the truth.",
                       epilog=JSON_NOTE)
    p.add_argument("--material", default="glossy-plastic", metavar="NAME|PATH",
                   help="a built-in material (" + ", ".join(options.builtin_names()) + "), a shipped measured "
                        "material (merl/dark-red-paint; gonio materials lists them) or a MERL .binary table "
                        "(default glossy-plastic)")
    p.add_argument("--rate", type=options.rate, default=0.05,
                   help="share of the valid cells to measure (default 0.05)")
    p.add_argument("--seed", type=options.non_negative_int, default=0, help="seed of the plan's draw (default 0)")
    options.add_exposure_options(p, "auto", "default auto")
    options.add_budget_option(p)
    p.add_argument("--every", type=options.positive_int, default=None, metavar="K",
                   help="reconstruct online every K readings (default: four times per run)")
    p.add_argument("--drift", type=options.finite_float, default=0.0, metavar="FRACTION_PER_HOUR",
                   help="the simulated lamp's drift per rig hour, in [-1, 1] (gonio sim --drift; default 0)")
    p.add_argument("--out", type=Path, default=Path("gonio-demo"), metavar="DIR",
                   help="folder of the store, table, picture and report (default ./gonio-demo)")
    options.add_method_options(p)
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: render_psnr, paper_psnr, log_rmse, readings, seconds, table, ...")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args):
    from ..acquisition.demo import material_name, run_demo
    from ..acquisition.engine import favour_run_threads

    prior = options.method_prior(args)
    favour_run_threads()
    with RunBar(f"demo {material_name(args.material)}") as bar:
        result = run_demo(args.material, args.rate, args.seed, every=args.every, **options.exposure_arguments(args),
                          out_dir=args.out, on_progress=bar, command=args.command, drift=args.drift, prior=prior)
    sidecar = _sidecar(result.db, result.run, result.table)
    if args.json:
        print_json({**result.as_dict(), "provenance": str(sidecar)})
        return
    print(f"{result.material}: {result.readings:,} readings ({percent(args.rate)} plan) in "
          f"{result.acquisition_seconds:.1f} s ({result.readings_per_s:.0f}/s), total {result.seconds:.1f} s")
    print_metrics(result.metrics)
    if result.estimated_render_psnr is not None:
        print(f"estimated render PSNR (online, no truth used): {result.estimated_render_psnr:.2f} dB")
    for path in (result.table, sidecar, result.png, result.report):
        print(f"wrote {path}")
