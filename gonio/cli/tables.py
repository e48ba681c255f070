"""``gonio render``, ``gonio eval`` and ``gonio trial``: the commands that work on MERL tables.

Each table they take is a MERL ``.binary`` file or a material by name: a
built-in one or a shipped measured one (``merl/dark-red-paint``, see
``gonio materials``), as :func:`gonio.reconstruction.materials.check_material`
reads them.

``render`` draws a table's three protocol spheres, ``eval`` scores a
candidate table against a reference with the three metrics of EVALUATION.md,
and ``trial`` samples a reference, reconstructs it
(:func:`gonio.reconstruction.trial.run_trial`) and scores the result.
"""

from __future__ import annotations

import argparse

from ..bench import common
from ..reconstruction.sampling import percent
from . import options
from .options import JSON_NOTE, UsageError, check_output, print_json, print_metrics


def named():
    """How a table may be named instead of a file, for help texts."""
    return ("(a built-in, " + ", ".join(options.builtin_names()) + ", or a shipped measured material such as "
            "merl/dark-red-paint: gonio materials lists them)")


# --------------------------------------------------------------------------- render


def add_render(sub):
    p = sub.add_parser("render", help="render a table's three protocol spheres to a PNG",
                       description="Render the three spheres of the evaluation protocol (lights L1, L2, L3) "
                                   "of a MERL table side by side, each with its own exposure.")
    p.add_argument("table", metavar="TABLE.binary", help="MERL .binary table, or a material by name " + named())
    p.add_argument("-o", "--output", metavar="OUT.png", required=True, help="PNG file to write")
    p.set_defaults(func=cmd_render)


def cmd_render(args):
    from ..reconstruction.materials import check_material
    from ..reconstruction.pictures import render_png

    check_output(args.output)
    render_png(check_material(args.table, "table"), args.output)
    print(f"wrote {args.output}")


# --------------------------------------------------------------------------- eval


def add_eval(sub):
    p = sub.add_parser("eval", help="score a candidate table against a reference (EVALUATION.md)",
                       description="Print the three metrics of EVALUATION.md: render PSNR (metric 1, the "
                                   "headline), paper-style 8-bit PSNR (metric 2) and cosine-weighted log "
                                   "RMSE (metric 3). The exposure comes from the reference.",
                       epilog=JSON_NOTE)
    p.add_argument("reference", metavar="REFERENCE.binary", help="MERL .binary table, or a material by name " + named())
    p.add_argument("candidate", metavar="CANDIDATE.binary", help="MERL .binary table (or a material by name)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {render_psnr, paper_psnr, log_rmse} (inf as null)")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args):
    from ..reconstruction.materials import check_material
    from ..reconstruction.metrics import evaluate

    values = evaluate(check_material(args.reference, "reference"), check_material(args.candidate, "candidate"))
    if args.json:
        print_json(values)
    else:
        print_metrics(values)


# --------------------------------------------------------------------------- trial

SENSORS = ("default",)


def exposure_policy(text):
    """``auto`` (a run's policy), ``ideal`` or a number of ms in (0, 60000]."""
    from ..reconstruction.sensor_noise import SensorNoiseError, check_exposure

    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        return check_exposure(str(text))
    except SensorNoiseError as error:
        try:
            float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"exposure {text!r} is not 'auto', 'ideal' or a number of ms") from None
        raise argparse.ArgumentTypeError(str(error)) from None


def max_exposure(text):
    """A cap in ms in (0, 60000]."""
    from ..reconstruction.sensor_noise import MAX_EXPOSURE_MS, SensorNoiseError, check_exposure

    try:
        value = check_exposure(str(text))
    except SensorNoiseError:
        value = None
    if not isinstance(value, float):
        raise argparse.ArgumentTypeError(f"max exposure {text!r} is not a number of ms in (0, {MAX_EXPOSURE_MS:g}]")
    return value



def add_trial(sub):
    p = sub.add_parser(
        "trial", help="sample a reference, reconstruct it and score the result",
        description="Sample round(RATE x valid cells) cells of a reference table (drawn per block), "
                    "reconstruct the whole table from them and score it against the reference with the "
                    "three metrics of EVALUATION.md.",
        epilog="With --noise SIGMA each sampled value is multiplied by (1 + SIGMA * N(0, 1)) (relative "
               "Gaussian noise drawn with numpy.random.default_rng(SEED)) and SIGMA is declared to the "
               "reconstructor. With --sensor default each sampled value is read through the rig's sensor "
               "model instead (lamp reference, shot and read noise, dark subtraction) at --exposure MS "
               "(fixed), --exposure auto (a run's own policy and time budget, as gonio demo measures: the draw "
               "is planned on --rig, default the reference rig, so only the cells it reaches are measured, in "
               "the plan's order, each exposure chosen from the readings before it, on gonio demo's simulator: "
               "the readings gonio demo stores at the same rate and seed) or --exposure ideal (each reading's "
               "exposure chosen from the true signal to fill half the full well, no budget), and each reading's "
               "standard deviation is given to the reconstructor (--ignore-noise: the readings are treated as "
               "exact). "
               "--reachable-only keeps the sampled cells the default rig can reach, as gonio demo measures. "
               "The score is always against the clean reference. " + JSON_NOTE)
    p.add_argument("reference", metavar="REFERENCE.binary", nargs="?",
                   help="MERL .binary table to sample, or a material by name " + named())
    p.add_argument("--builtin", metavar="NAME", choices=options.builtin_names(),
                   help="use a built-in analytic material instead of a file: " + ", ".join(options.builtin_names()))
    p.add_argument("--rate", type=options.rate, required=True,
                   help="fraction of the valid cells measured, in (0, 1] (e.g. 0.05 or 5%%)")
    p.add_argument("--seed", type=options.non_negative_int, default=0, help="seed of the draw (default 0)")
    p.add_argument("--method", choices=("fast", "paper", "pca", "prior"), default=None,
                   help="prior: fast's solve with a learned prior filling what no reading covers (the default "
                        "when a prior is available: --prior given or the default prior built); fast: gonio's "
                        "global solver (the default otherwise); pca: Nielsen et al.'s ridge fit of the prior's "
                        "components; paper: the seed's block-wise SPGL1 (slow)")
    p.add_argument("--prior", metavar="PRIOR.npz", default=None,
                   help="the learned prior of --method prior/pca: a file of gonio prior train, or 'default' "
                        "(the MERL fits without the six seeds, trained into the cache on first use)")
    p.add_argument("--rig", metavar="default|RIG.toml", default=None,
                   help="sample only the cells this rig can reach (default: the reference rig; same as "
                        "--reachable-only with 'default')")
    p.add_argument("--noise", type=options.noise, default=0.0, metavar="SIGMA",
                   help="relative Gaussian noise of each reading (default 0: exact readings)")
    p.add_argument("--sensor", choices=SENSORS, default=None,
                   help="read the samples through this sensor model (default: the simulator's sensor)")
    p.add_argument("--exposure", type=exposure_policy, default=None, metavar="MS|auto|ideal",
                   help="with --sensor: a fixed exposure in ms (default 10), auto (a run's policy on a plan, "
                        "within its time budget) or ideal (from the true signal, no budget)")
    p.add_argument("--max-exposure-ms", type=max_exposure, default=None, metavar="MS",
                   help="with --sensor --exposure auto or ideal: the longest exposure (default 1000)")
    p.add_argument("--exposure-target", type=options.exposure_target, default=None, metavar="SHARE",
                   help="with --sensor --exposure auto: the share of full well aimed at (default 0.5)")
    options.add_budget_option(p)
    p.add_argument("--ignore-noise", action="store_true",
                   help="with --sensor: treat the readings as exact (no per-reading uncertainty)")
    p.add_argument("--reachable-only", action="store_true",
                   help="measure only the sampled cells the default rig can reach")
    p.add_argument("--block", type=options.block, default=None, metavar="AxBxC",
                   help="block shape of the per-block draw (default 10x10x10); with --method paper "
                        "also the reconstruction block")
    p.add_argument("-o", "--output", metavar="OUT.binary", help="write the reconstruction as a MERL table")
    p.add_argument("--png", metavar="OUT.png", help="write a reference / reconstruction / error picture")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the three metrics, samples, seconds (reconstruction "
                        "only), method, rate, seed, noise, block, material")
    p.set_defaults(func=cmd_trial)


def _reference(args):
    """``(table, material name)`` of ``REFERENCE.binary`` (or a material's name) or ``--builtin NAME``."""
    from ..reconstruction.materials import builtin_table, check_material, is_builtin, material_name

    if (args.reference is None) == (args.builtin is None):
        raise UsageError("give either REFERENCE.binary or --builtin NAME (see 'gonio trial --help')")
    name = args.builtin
    if name is None and is_builtin(args.reference):
        name = args.reference
    if name is not None:
        return builtin_table(name), name
    return check_material(args.reference, "reference"), material_name(args.reference)


def _sensor_options(args):
    """The keyword arguments of :func:`run_trial` for the sensor flags; refuses flags that do not fit.

    ``--exposure auto`` gives ``planned``: the plan to make of the trial's draw (:func:`_planned_readings`).
    """
    from ..reconstruction.sensor_noise import DEFAULT_MAX_EXPOSURE_MS, SensorFigures
    from ..reconstruction.trial import DEFAULT_TRIAL_EXPOSURE_MS

    given = [flag for flag, value in (("--exposure", args.exposure), ("--max-exposure-ms", args.max_exposure_ms),
                                      ("--exposure-target", args.exposure_target),
                                      ("--exposure-budget", args.exposure_budget),
                                      ("--ignore-noise", args.ignore_noise or None)) if value is not None]
    if args.sensor is None:
        if given:
            raise UsageError(f"{given[0]} needs --sensor (e.g. --sensor default)")
        return {}
    if args.noise:
        raise UsageError("give either --noise or --sensor, not both")
    if args.method not in ("fast", "prior"):
        raise UsageError("--sensor needs --method fast or prior (per-reading uncertainties are weighed by those)")
    exposure = DEFAULT_TRIAL_EXPOSURE_MS if args.exposure is None else args.exposure
    if args.max_exposure_ms is not None and not isinstance(exposure, str):
        raise UsageError("--max-exposure-ms caps --exposure auto or ideal; with a fixed exposure leave it out")
    for flag, value in (("--exposure-target", args.exposure_target), ("--exposure-budget", args.exposure_budget)):
        if value is not None and exposure != "auto":
            raise UsageError(f"{flag} is for --exposure auto (a run's policy), not --exposure {exposure}")
    if exposure == "auto":
        if args.reachable_only and args.rig not in (None, "default"):
            raise UsageError("--reachable-only measures the default rig's reach; with --rig leave it out")
        return dict(planned=dict(exposure="auto", max_exposure_ms=args.max_exposure_ms,
                                 exposure_target=args.exposure_target, exposure_budget=args.exposure_budget),
                    weigh=not args.ignore_noise)
    cap = DEFAULT_MAX_EXPOSURE_MS if args.max_exposure_ms is None else args.max_exposure_ms
    return dict(sensor=SensorFigures.default(), exposure=exposure, max_exposure_ms=cap,
                weigh=not args.ignore_noise)


def _planned_readings(reference, args, rig, exposure):
    """``readings=`` of :func:`run_trial` for ``--exposure auto``: the trial's draw planned on ``rig`` and read
    as a run on ``gonio demo``'s simulator (``gonio sim``, seed 0) reads it (:mod:`gonio.acquisition.offline_run`),
    so ``gonio trial --seed N`` reads what ``gonio demo --seed N`` stores."""
    from ..acquisition.offline_run import PlannedReadings
    from ..acquisition.planner import make_plan
    from ..reconstruction.sampling import DEFAULT_BLOCK

    block = DEFAULT_BLOCK if args.block is None else args.block
    plan = make_plan(args.rate, args.seed, block=block, rig=rig, **exposure)
    return PlannedReadings(reference, plan, seed=0)


def _rig(name):
    """The rig of ``--rig``: ``default`` (or none) for the reference rig, else a RIG.toml file."""
    from ..devices.rig_model import RigModel

    return RigModel.default() if name in (None, "default") else RigModel.load(name)


def cmd_trial(args):
    from ..reconstruction.merl import write_merl
    from ..reconstruction.pictures import comparison_png
    from ..reconstruction.trial import run_trial

    check_output(args.output)
    check_output(args.png)
    args.method, prior = options.method_and_prior(args)
    extra = _sensor_options(args)
    planned = extra.pop("planned", None)
    if prior is not None:
        extra["prior"] = prior
    if args.reachable_only or args.rig is not None or planned is not None:
        rig = _rig(args.rig)
        extra["measurable"] = rig.reachable_mask()
    reference, material = _reference(args)
    if planned is not None:
        extra["readings"] = _planned_readings(reference, args, rig, planned)
    with common.fraction_bar(f"{args.method} {percent(args.rate)}") as progress:
        try:
            record, table = run_trial(reference, args.rate, seed=args.seed, method=args.method,
                                      noise=args.noise, block=args.block, progress=progress, **extra)
        except ValueError as error:  # e.g. a table with no valid cell to sample
            raise UsageError(f"{args.reference or args.builtin}: {error}") from None
    record["material"] = material
    if args.output:
        write_merl(args.output, table)
    noise = f", noise {args.noise:g}" if args.noise else ""
    if args.sensor:
        exposure = (f"{record['exposure']} exposure" if isinstance(record["exposure"], str)
                    else f"{record['exposure']:g} ms")
        if "rig_hours" in record:
            exposure += f" ({record['rig_hours']:.2f} rig hours)"
        noise = f", sensor {args.sensor} at {exposure}{'' if record['weighted'] else ', noise ignored'}"
    if "measurable" in extra:
        noise += f", reachable only ({record['measured_share']:.0%} of the sampled cells)"
    if args.png:
        title = (f"{material}: {args.method}, {percent(args.rate)} sampling "
                 f"({record['samples']:,} cells, seed {args.seed}{noise})")
        metrics = {k: record[k] for k in ("render_psnr", "paper_psnr", "log_rmse")}
        comparison_png(reference, table, args.png, metrics=metrics, title=title)
    if args.json:
        print_json(record)
        return
    print(f"{material}: {args.method}, {percent(args.rate)} sampling = {record['samples']:,} cells "
          f"(seed {args.seed}{noise}), reconstructed in {record['seconds']:.2f} s")
    print_metrics(record)
    for path in (args.output, args.png):
        if path:
            print(f"wrote {path}")
