"""The ``gonio`` command: a thin layer over the library.

Each subcommand is one ``_add_<name>`` function that registers its parser
and one ``_cmd_<name>`` function that calls the library and prints; the work
itself lives in library functions the API calls too
(:func:`gonio.reconstruction.trial.run_trial`, :mod:`gonio.bench`).

Errors a user can cause (a missing or malformed file, a bad option value, a
folder that cannot be written) print one line ``gonio: error: ...`` on stderr
and exit with status 2, never a traceback.  Progress bars go to stderr, and
only when it is a terminal, so ``--json`` output on stdout stays pure JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from pathlib import Path

from . import __version__
from .bench import common
from .errors import GonioError
from .jsonable import jsonable

PROG = "gonio"

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

JSON_NOTE = ("With --json, infinite figures (a perfect match: PSNR of identical renders) are "
             "written as null, since JSON has no infinity.")


class UsageError(GonioError):
    """Something the user asked for cannot be done; the message says what and what is accepted."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``gonio: error: ...``."""

    def error(self, message):
        raise UsageError(f"{message} (see '{self.prog} --help')")


# --------------------------------------------------------------------------- option types


def _rate(text):
    """A sampling rate: a fraction in (0, 1] such as ``0.05``, or a percentage such as ``5%``."""
    from .reconstruction.trial import check_rate

    t = str(text).strip()
    try:
        value = float(t[:-1]) / 100 if t.endswith("%") else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"rate {text!r} is not a number; give a fraction in (0, 1], e.g. 0.05 (or 5%)") from None
    try:
        return check_rate(value)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _block(text):
    from .reconstruction.sampling import parse_block

    try:
        return parse_block(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _non_negative_int(text):
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= 0")
    return value


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= 1")
    return value


def _noise(text):
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(
            f"noise {text!r} is not a relative standard deviation >= 0 (e.g. 0.01 for 1 %)")
    return value


# --------------------------------------------------------------------------- helpers


def _check_output(path):
    """Fail now, not after a long reconstruction, if ``path`` cannot be written."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{path}: is a folder; give a file name to write")
    if not path.parent.is_dir():
        raise UsageError(f"{path}: folder {path.parent} does not exist")


def _format_db(value):
    return "inf dB" if math.isinf(value) else f"{value:.2f} dB"


def _metric_lines(values):
    rows = [
        ("render PSNR (metric 1)", _format_db(values["render_psnr"])),
        ("paper PSNR (metric 2)", _format_db(values["paper_psnr"])),
        ("log RMSE (metric 3)", f"{values['log_rmse']:.4f}"),
    ]
    return [f"{label:<22}  {value}" for label, value in rows]


def _print_json(obj):
    print(json.dumps(jsonable(obj), allow_nan=False))


# --------------------------------------------------------------------------- render


def _add_render(sub):
    p = sub.add_parser("render", help="render a table's three protocol spheres to a PNG",
                       description="Render the three spheres of the evaluation protocol (lights L1, L2, L3) "
                                   "of a MERL table side by side, each with its own exposure.")
    p.add_argument("table", metavar="TABLE.binary", help="MERL .binary table")
    p.add_argument("-o", "--output", metavar="OUT.png", required=True, help="PNG file to write")
    p.set_defaults(func=_cmd_render)


def _cmd_render(args):
    from .reconstruction.merl import read_merl
    from .reconstruction.pictures import render_png

    _check_output(args.output)
    render_png(read_merl(args.table), args.output)
    print(f"wrote {args.output}")


# --------------------------------------------------------------------------- eval


def _add_eval(sub):
    p = sub.add_parser("eval", help="score a candidate table against a reference (EVALUATION.md)",
                       description="Print the three metrics of EVALUATION.md: render PSNR (metric 1, the "
                                   "headline), paper-style 8-bit PSNR (metric 2) and cosine-weighted log "
                                   "RMSE (metric 3). The exposure comes from the reference.",
                       epilog=JSON_NOTE)
    p.add_argument("reference", metavar="REFERENCE.binary")
    p.add_argument("candidate", metavar="CANDIDATE.binary")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {render_psnr, paper_psnr, log_rmse} (inf as null)")
    p.set_defaults(func=_cmd_eval)


def _cmd_eval(args):
    from .reconstruction.merl import read_merl
    from .reconstruction.metrics import evaluate

    values = evaluate(read_merl(args.reference), read_merl(args.candidate))
    if args.json:
        _print_json(values)
    else:
        print("\n".join(_metric_lines(values)))


# --------------------------------------------------------------------------- trial


def _add_trial(sub):
    p = sub.add_parser(
        "trial", help="sample a reference, reconstruct it and score the result",
        description="Sample round(RATE x valid cells) cells of a reference table (drawn per block), "
                    "reconstruct the whole table from them and score it against the reference with the "
                    "three metrics of EVALUATION.md.",
        epilog="With --noise SIGMA each sampled value is multiplied by (1 + SIGMA * N(0, 1)) (relative "
               "Gaussian noise drawn with numpy.random.default_rng(SEED)) and SIGMA is declared to the "
               "reconstructor; the score is always against the clean reference. " + JSON_NOTE)
    p.add_argument("reference", metavar="REFERENCE.binary", nargs="?",
                   help="MERL .binary table to sample (or the name of a built-in material)")
    p.add_argument("--builtin", metavar="NAME", choices=_builtin_names(),
                   help="use a built-in analytic material instead of a file: " + ", ".join(_builtin_names()))
    p.add_argument("--rate", type=_rate, required=True,
                   help="fraction of the valid cells measured, in (0, 1] (e.g. 0.05 or 5%%)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the draw (default 0)")
    p.add_argument("--method", choices=("fast", "paper"), default="fast",
                   help="fast: gonio's global solver (default); paper: the seed's block-wise SPGL1 (slow)")
    p.add_argument("--noise", type=_noise, default=0.0, metavar="SIGMA",
                   help="relative Gaussian noise of each reading (default 0: exact readings)")
    p.add_argument("--block", type=_block, default=None, metavar="AxBxC",
                   help="block shape of the per-block draw (default 10x10x10); with --method paper "
                        "also the reconstruction block")
    p.add_argument("-o", "--output", metavar="OUT.binary", help="write the reconstruction as a MERL table")
    p.add_argument("--png", metavar="OUT.png", help="write a reference / reconstruction / error picture")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the three metrics, samples, seconds (reconstruction "
                        "only), method, rate, seed, noise, block, material")
    p.set_defaults(func=_cmd_trial)


def _builtin_names():
    from .reconstruction.materials import BUILTIN

    return list(BUILTIN)


def _reference(args):
    """``(table, material name)`` of ``REFERENCE.binary`` or ``--builtin NAME``."""
    from .reconstruction.materials import builtin_table, is_builtin
    from .reconstruction.merl import read_merl

    if (args.reference is None) == (args.builtin is None):
        raise UsageError("give either REFERENCE.binary or --builtin NAME (see 'gonio trial --help')")
    name = args.builtin
    if name is None and is_builtin(args.reference):
        name = args.reference
    if name is not None:
        return builtin_table(name), name
    return read_merl(args.reference), Path(args.reference).name.removesuffix(".binary")


def _cmd_trial(args):
    from .reconstruction.merl import write_merl
    from .reconstruction.pictures import comparison_png
    from .reconstruction.trial import run_trial

    _check_output(args.output)
    _check_output(args.png)
    reference, material = _reference(args)
    with common.fraction_bar(f"{args.method} {common.percent(args.rate)}") as progress:
        try:
            record, table = run_trial(reference, args.rate, seed=args.seed, method=args.method,
                                      noise=args.noise, block=args.block, progress=progress)
        except ValueError as error:  # e.g. a table with no valid cell to sample
            raise UsageError(f"{args.reference or args.builtin}: {error}") from None
    record["material"] = material
    if args.output:
        write_merl(args.output, table)
    if args.png:
        noise = f", noise {args.noise:g}" if args.noise else ""
        title = (f"{material}: {args.method}, {common.percent(args.rate)} sampling "
                 f"({record['samples']:,} cells, seed {args.seed}{noise})")
        metrics = {k: record[k] for k in ("render_psnr", "paper_psnr", "log_rmse")}
        comparison_png(reference, table, args.png, metrics=metrics, title=title)
    if args.json:
        _print_json(record)
        return
    noise = f", noise {args.noise:g}" if args.noise else ""
    print(f"{material}: {args.method}, {common.percent(args.rate)} sampling = {record['samples']:,} cells "
          f"(seed {args.seed}{noise}), reconstructed in {record['seconds']:.2f} s")
    print("\n".join(_metric_lines(record)))
    for path in (args.output, args.png):
        if path:
            print(f"wrote {path}")


# --------------------------------------------------------------------------- bench


def _add_bench(sub):
    p = sub.add_parser("bench", help="run a benchmark and write its report to benchmarks/results/",
                       description="Reproducible benchmarks. Each writes NAME.json (every trial; inf as "
                                   "null) and NAME.md (the report) into --out, rewritten after every trial "
                                   "so an interrupted run leaves a partial report; --resume skips the "
                                   "trials already recorded. See benchmarks/README.md.")
    benches = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for add in (_add_bench_paper_table, _add_bench_generalisation, _add_bench_paper_blocks, _add_bench_rig,
                _add_bench_service, _add_bench_sim_quality):
        add(benches)


def _common_bench_options(p, tables=True):
    if tables:
        p.add_argument("--merl-dir", type=Path, default=None, metavar="DIR",
                       help="folder of <material>.binary tables; missing ones are generated there "
                            f"(default ${common.MERL_DIR_VAR} or {common.CACHE_ROOT})")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.add_argument("--resume", action="store_true", help="keep the trials already in the JSON file")
    p.add_argument("--tools-dir", type=Path, default=None, metavar="DIR",
                   help=f"folder of {common.TOOL_NAME} (default ${common.SHARED_DIR_VAR}/tools, else "
                        "../shared/tools next to the gonio checkout)")


def _print_outputs(out, name):
    for suffix in ("md", "json"):
        print(f"wrote {Path(out) / f'{name}.{suffix}'}")


def _add_bench_paper_table(benches):
    p = benches.add_parser(
        "paper-table", help="fast vs paper vs the seed's published figures, with the targets",
        description="For each material, rate and seed: fast and paper on the same samples, the three "
                    "metrics and the reconstruction time; then a speed check (fast and paper 3 times "
                    "each at 5 % on dark-red-paint, alternating) and a memory check (peak RSS of a fresh process running "
                    "one fast 5 % reconstruction); PASS/FAIL for each target. Slow: paper takes a minute "
                    "or more per trial.")
    p.add_argument("--rates", type=_rate, nargs="+", default=list(common.PROTOCOL_RATES), metavar="RATE",
                   help="sampling rates (default " + " ".join(f"{r:g}" for r in common.PROTOCOL_RATES) + ")")
    p.add_argument("--seeds", type=_positive_int, default=1, metavar="N", help="seeds 0..N-1 (default 1)")
    p.add_argument("--materials", nargs="+", default=list(common.SEED_MATERIALS), metavar="NAME",
                   help="materials (default the seed's six)")
    p.add_argument("--remeasure-speed", action="store_true",
                   help="with --resume: time the speed and memory checks again (paper included) "
                        "instead of reusing the table's trial times")
    _common_bench_options(p)
    p.set_defaults(func=_cmd_bench_paper_table)


def _cmd_bench_paper_table(args):
    from .bench import paper_table

    data = paper_table.run(merl_dir=args.merl_dir or common.default_merl_dir(), rates=args.rates,
                           seeds=args.seeds, materials=args.materials, out=args.out, command=args.command,
                           resume=args.resume, tools_dir=args.tools_dir,
                           remeasure_speed=args.remeasure_speed)
    for t in data["targets"]:
        print(f"({t['id']}) {paper_table._status(t['passed'], t['complete'])}: {t['target']}: {t['detail']}")
    _print_outputs(args.out, paper_table.NAME)


def _add_bench_generalisation(benches):
    p = benches.add_parser(
        "generalisation", help="fast on every material of the MERL, RGL and Nielsen sets",
        description="Run fast at one rate (seed 0) on every material of each database, generating missing "
                    "tables with nbrdf_to_merl.py into the cache; report min / median / max of metric 1, "
                    "the worst materials, how many fall under 40 dB, and the time per material.")
    p.add_argument("--db", nargs="+", choices=common.DATABASES, default=list(common.DATABASES),
                   help="databases (default all three)")
    p.add_argument("--rate", type=_rate, default=0.05, help="sampling rate (default 0.05)")
    p.add_argument("--cache", type=Path, default=None, metavar="DIR",
                   help=f"root of the table cache; tables go to DIR/<db> (default {common.CACHE_ROOT})")
    p.add_argument("--limit", type=_positive_int, default=None, metavar="N",
                   help="only the first N materials of each database")
    _common_bench_options(p, tables=False)
    p.set_defaults(func=_cmd_bench_generalisation)


def _cmd_bench_generalisation(args):
    from .bench import generalisation

    data = generalisation.run(dbs=args.db, rate=args.rate, cache=args.cache, limit=args.limit, out=args.out,
                              command=args.command, resume=args.resume, tools_dir=args.tools_dir)
    for db, s in data["summary"].items():
        print(f"{db}: {s['materials']} materials, metric 1 min {common.fmt(s['render_psnr_min'])} / median "
              f"{common.fmt(s['render_psnr_median'])} / max {common.fmt(s['render_psnr_max'])} dB, "
              f"{s['under_40_db']} under 40 dB; worst: {', '.join(s['worst'])}")
    _print_outputs(args.out, generalisation.NAME)


def _add_bench_paper_blocks(benches):
    from .bench import paper_blocks

    p = benches.add_parser(
        "paper-blocks", help="the paper baseline at several block shapes",
        description="Run the paper method at several block shapes (each used both to draw the samples per "
                    "block and to reconstruct) and report metrics 1-3 and the time, documenting the "
                    "baseline's block choice.")
    p.add_argument("--materials", nargs="+", default=list(paper_blocks.DEFAULT_MATERIALS), metavar="NAME",
                   help="materials (default " + " ".join(paper_blocks.DEFAULT_MATERIALS) + ")")
    p.add_argument("--rate", type=_rate, default=paper_blocks.DEFAULT_RATE, help="sampling rate (default 0.05)")
    p.add_argument("--blocks", type=_block, nargs="+", default=list(paper_blocks.DEFAULT_BLOCKS),
                   metavar="AxBxC", help="block shapes (default "
                   + " ".join("x".join(map(str, b)) for b in paper_blocks.DEFAULT_BLOCKS) + ")")
    p.add_argument("--seeds", type=_positive_int, default=1, metavar="N", help="seeds 0..N-1 (default 1)")
    _common_bench_options(p)
    p.set_defaults(func=_cmd_bench_paper_blocks)


def _cmd_bench_paper_blocks(args):
    from .bench import paper_blocks

    paper_blocks.run(merl_dir=args.merl_dir or common.default_merl_dir(), materials=args.materials,
                     rate=args.rate, blocks=args.blocks, seeds=args.seeds, out=args.out, command=args.command,
                     resume=args.resume, tools_dir=args.tools_dir)
    _print_outputs(args.out, paper_blocks.NAME)


def _add_bench_sim_quality(benches):
    from .bench import sim_quality

    p = benches.add_parser(
        "sim-quality", help="gonio demo on the six seed materials, scored against the clean tables",
        description="For each material, one gonio demo --material TABLE in a fresh process (simulator with "
                    "its default noise, a plan on the reference rig, acquisition over the serial protocol "
                    "into SQLite, online fast reconstruction), scored against the clean table. Target: "
                    f"Metric 1 of {sim_quality.TARGET_MATERIAL} at 5 % >= {sim_quality.TARGET_DB:g} dB. Then "
                    "times the README's gonio demo (built-in material) --demo-runs times; target: every run "
                    f"under {sim_quality.TARGET_DEMO_SECONDS:g} s.")
    p.add_argument("--demo-runs", type=_non_negative_int, default=sim_quality.DEFAULT_DEMO_RUNS, metavar="N",
                   help=f"fresh default demos to time (default {sim_quality.DEFAULT_DEMO_RUNS}; 0 skips)")
    p.add_argument("--rate", type=_rate, default=sim_quality.DEFAULT_RATE,
                   help=f"share of the valid cells to plan (default {sim_quality.DEFAULT_RATE:g})")
    p.add_argument("--materials", nargs="+", default=list(common.SEED_MATERIALS), metavar="NAME",
                   help="materials (default the seed's six)")
    _common_bench_options(p)
    p.set_defaults(func=_cmd_bench_sim_quality)


def _cmd_bench_sim_quality(args):
    from .bench import sim_quality

    data = sim_quality.run(merl_dir=args.merl_dir or common.default_merl_dir(), rate=args.rate,
                           materials=args.materials, out=args.out, command=args.command, resume=args.resume,
                           tools_dir=args.tools_dir, demo_runs=args.demo_runs)
    for r in data["results"]:
        print(f"{r['material']}: metric 1 {common.fmt(r['render_psnr'])} dB, metric 2 "
              f"{common.fmt(r['paper_psnr'])} dB, metric 3 {common.fmt(r['log_rmse'], '.4f')}")
    for target in (data["target"], data["demo_target"]):
        print(f"{target['target']}: {common.verdict(target['passed'])}")
    _print_outputs(args.out, sim_quality.NAME)


def _add_bench_rig(benches):
    from .bench import rig

    p = benches.add_parser(
        "rig", help="move + measure round trips per second of SerialRig against the simulator",
        description="Start a fresh simulator (gonio sim --speed 0) over a socket, then over a pty; connect "
                    "SerialRig, home, and time N cycles of move_to (alternating reachable poses) + measure. "
                    f"Target: at least {rig.TARGET:.0f} round trips per second over the socket.")
    p.add_argument("--round-trips", type=_positive_int, default=rig.DEFAULT_ROUND_TRIPS, metavar="N",
                   help=f"timed move + measure cycles per transport (default {rig.DEFAULT_ROUND_TRIPS})")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {socket_round_trips_per_s, pty_round_trips_per_s, ...}")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.set_defaults(func=_cmd_bench_rig)


def _cmd_bench_rig(args):
    from .bench import rig
    from .devices.base import DeviceError

    try:
        data = rig.run(round_trips=args.round_trips, out=args.out, command=args.command)
    except DeviceError as error:
        raise common.BenchError(f"the rig bench failed: {str(error).splitlines()[0]}") from None
    if args.json:
        _print_json({"socket_round_trips_per_s": data["socket_round_trips_per_s"],
                     "pty_round_trips_per_s": data["pty_round_trips_per_s"],
                     "round_trips": args.round_trips, "target_passed": data["target_passed"]})
        return
    for r in data["results"]:
        print(f"{r['transport']}: {r['round_trips']} round trips in {r['seconds']:.2f} s = "
              f"{r['round_trips_per_s']:.0f} round trips/s ({r['mean_round_trip_ms']:.3f} ms each)")
    status = "PASS" if data["target_passed"] else "FAIL"
    print(f"{status}: at least {rig.TARGET:.0f} round trips/s over the socket")
    _print_outputs(args.out, rig.NAME)


def _add_bench_service(benches):
    from .bench import service

    p = benches.add_parser(
        "service", help="readings per second through the REST API, and progress-poll latency",
        description="Start gonio serve and a simulator (--speed 0, socket), create and start a run through the HTTP "
                    "API, and poll GET /runs/ID from several threads while it measures and reconstructs online. "
                    f"Targets: at least {service.TARGET_READINGS_PER_S:.0f} readings stored per second end to end, "
                    f"poll p99 under {service.TARGET_POLL_P99_MS:.0f} ms.")
    p.add_argument("--material", default=service.DEFAULT_MATERIAL, metavar="NAME|PATH",
                   help=f"the simulator's material (default {service.DEFAULT_MATERIAL})")
    p.add_argument("--rate", type=_rate, default=service.DEFAULT_RATE, help="the plan's rate (default 0.05)")
    p.add_argument("--pollers", type=_positive_int, default=service.DEFAULT_POLLERS, metavar="N",
                   help=f"polling threads (default {service.DEFAULT_POLLERS})")
    p.add_argument("--interval", type=_non_negative_float, default=service.DEFAULT_INTERVAL, metavar="S",
                   help=f"seconds between two polls of a thread (default {service.DEFAULT_INTERVAL:g})")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {readings_per_s, poll_p50_ms, poll_p99_ms, ...}")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.set_defaults(func=_cmd_bench_service)


def _cmd_bench_service(args):
    from .bench import service

    data = service.run(material=args.material, rate=args.rate, pollers=args.pollers, interval=args.interval,
                       out=args.out, command=args.command)
    keys = ("readings_per_s", "poll_p50_ms", "poll_p99_ms", "poll_p99_reconstructing_ms", "poll_p99_final_ms",
            "readings", "acquisition_seconds", "polls_acquiring", "poll_failures", "metrics", "target_passed")
    if args.json:
        _print_json({key: data[key] for key in keys})
        return
    print(f"{data['readings']:,} readings in {data['acquisition_seconds']:.1f} s = {data['readings_per_s']:.0f} "
          f"readings/s stored end to end ({'PASS' if data['readings_passed'] else 'FAIL'}: >= "
          f"{service.TARGET_READINGS_PER_S:.0f})")
    print(f"{data['polls_acquiring']:,} polls during the acquisition: p50 {common.fmt(data['poll_p50_ms'], '.1f')} ms, "
          f"p99 {common.fmt(data['poll_p99_ms'], '.1f')} ms ({'PASS' if data['poll_passed'] else 'FAIL'}: < "
          f"{service.TARGET_POLL_P99_MS:.0f} ms); p99 while reconstructing "
          f"{common.fmt(data['poll_p99_reconstructing_ms'], '.1f')} ms")
    _print_outputs(args.out, service.NAME)


# --------------------------------------------------------------------------- sim


def _non_negative_float(text):
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number >= 0")
    return value


def _positive_float(text):
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number > 0")
    return value


def _finite_float(text):
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    return value


def _probability(text):
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a probability in [0, 1]")
    return value


def _add_sim(sub):
    from .sim.optics import DEFAULT_DARK, DEFAULT_FULL_WELL, DEFAULT_LAMP, DEFAULT_READ_NOISE
    from .sim.rig import AXIS_SYMBOLS, HOME_TIME

    p = sub.add_parser(
        "sim", help="run the simulated rig (protocol v1) on a TCP port or a pty",
        description="Serve a simulated gonioreflectometer speaking protocol v1 (docs/protocol.md) for a "
                    "material, one client at a time, until SIGTERM or Ctrl-C. On start it prints one line, "
                    "'listening on socket://HOST:PORT' (the real port) or 'listening on /dev/pts/N'.",
        epilog=f"Sensor: counts = dark + gain * exposure_ms * lamp * rho * cos(theta_i) (REF: without rho and "
               f"cos), dark {DEFAULT_DARK:g} counts, full well {DEFAULT_FULL_WELL:.0f} counts; noise Gaussian "
               f"with variance gain * signal + read_noise^2 (1 count = 1 electron at gain 1). HOME takes "
               f"{HOME_TIME:g} rig seconds, a MOVE the rig model's move time; one rig second lasts SPEED "
               f"wall seconds (0: instant, on a virtual clock that still counts the nominal durations for "
               f"the lamp drift). All randomness (noise, faults) comes from --seed.")
    p.add_argument("--material", required=True, metavar="NAME|PATH.binary",
                   help="a built-in material (" + ", ".join(_builtin_names()) + ") or a MERL .binary table")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="socket://HOST:PORT",
                       help="serve on a TCP socket (PORT 0: any free port)")
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    p.add_argument("--rig", type=Path, metavar="RIG.toml",
                   help="rig geometry file (default the reference rig, gonio/devices/default_rig.toml)")
    p.add_argument("--speed", type=_non_negative_float, default=1.0, metavar="S",
                   help="wall seconds per rig second: 1 real time (default), 0.1 ten times faster, 0 instant")
    p.add_argument("--seed", type=_non_negative_int, default=0, metavar="N",
                   help="seed of the noise and the faults; the serial number is SIM-<seed> (default 0)")
    p.add_argument("--no-noise", action="store_true", help="exact readings (no shot or read noise)")
    p.add_argument("--read-noise", type=_non_negative_float, default=DEFAULT_READ_NOISE, metavar="COUNTS",
                   help=f"read noise standard deviation in counts (default {DEFAULT_READ_NOISE:g})")
    p.add_argument("--drift", type=_finite_float, default=0.0, metavar="FRACTION_PER_HOUR",
                   help="lamp drift: lamp * (1 + drift * rig hours since start) (default 0)")
    p.add_argument("--lamp", type=_positive_float, default=DEFAULT_LAMP, metavar="COUNTS_PER_MS",
                   help=f"lamp level in counts per ms at gain 1, every channel (default {DEFAULT_LAMP:g})")
    p.add_argument("--corrupt-rate", type=_probability, default=0.0, metavar="P",
                   help="probability that each reply byte (but the newline) is replaced by another printable one")
    p.add_argument("--drop-rate", type=_probability, default=0.0, metavar="P",
                   help="probability that a reply is not sent (the request is still executed and cached)")
    p.add_argument("--stall-axis", type=str.upper, choices=AXIS_SYMBOLS, metavar="AXIS",
                   help="inject one stall: the axis (" + ", ".join(AXIS_SYMBOLS) + ") stops halfway through "
                        "its next move after --stall-after moves; STALL latches until RESET or HOME")
    p.add_argument("--stall-after", type=_non_negative_int, default=None, metavar="N",
                   help="accepted moves before the stall (default 0: the first move of that axis)")
    p.add_argument("--disconnect-after", type=_positive_int, default=None, metavar="N",
                   help="socket: close each connection after N requests (and accept a new one); pty: go "
                        "deaf for 0.5 s after every N requests")
    p.add_argument("--until-stdin-closes", action="store_true",
                   help="also stop when standard input reaches its end: a launcher holding a pipe to it "
                        "(gonio's own do) takes the simulator down with it, even when it is killed")
    p.set_defaults(func=_cmd_sim)


def _sim_table(material):
    from .reconstruction.materials import BUILTIN, is_builtin, load_material

    if is_builtin(material) or material.endswith(".binary"):
        return load_material(material)
    raise UsageError(f"unknown material {material!r}: give a built-in ({', '.join(BUILTIN)}) "
                     "or a MERL file NAME.binary")


def _cmd_sim(args):
    import signal

    from .devices.rig_file import RigConfigError
    from .devices.rig_model import RigModel
    from .sim import server
    from .sim.rig import SimulatedRig

    if args.stall_axis is None and args.stall_after is not None:
        raise UsageError("--stall-after needs --stall-axis (see 'gonio sim --help')")
    if args.listen is not None:
        try:
            host, port = server.parse_listen(args.listen)
        except ValueError as error:
            raise UsageError(str(error)) from None
    try:
        rig = RigModel.default() if args.rig is None else RigModel.load(args.rig)
    except RigConfigError as error:
        raise UsageError(str(error)) from None
    table = _sim_table(args.material)
    sim = SimulatedRig(table, rig, speed=args.speed, seed=args.seed, noise=not args.no_noise,
                       read_noise=args.read_noise, drift=args.drift, lamp=args.lamp,
                       corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate, stall_axis=args.stall_axis,
                       stall_after=args.stall_after or 0)

    def announce(address):
        print(f"listening on {address}", flush=True)

    def shutdown(signum, frame):
        raise server.Shutdown(signal.Signals(signum).name)

    previous = {s: signal.signal(s, shutdown) for s in (signal.SIGTERM, signal.SIGINT)}
    if args.until_stdin_closes:
        server.stop_at_end_of_stdin()
    try:
        if args.listen is not None:
            server.serve_socket(sim, host, port, announce, args.disconnect_after)
        else:
            server.serve_pty(sim, announce, args.disconnect_after)
    except server.Shutdown:
        pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


# --------------------------------------------------------------------------- acquire / demo


def _acquire_bar(engine, online, run_id, desc):
    """Follow a run on a tqdm bar (readings) with the live error estimate; returns the final state."""
    progress = engine.progress(run_id)
    bar = common.progress_bar(total=progress["planned"], initial=progress["done"], desc=desc, unit="reading",
                              leave=False)
    try:
        while True:
            state = engine.wait(run_id, timeout=0.25)
            progress = engine.progress(run_id)
            bar.update(progress["done"] - bar.n)
            last = (online.history or [None])[-1] if online is not None else None
            postfix = {}
            if progress["readings_per_s"]:
                postfix["rate"] = f"{progress['readings_per_s']:.0f}/s"
            if last and last.get("log_rmse") is not None:
                psnr = last.get("psnr")
                postfix["held-out"] = (f"{last['log_rmse']:.3f} log"
                                       + (f", {psnr:.1f} dB" if psnr is not None else "") + f" (v{last['version']})")
            if postfix:
                bar.set_postfix(postfix, refresh=False)
            if not engine.is_active(run_id) or state == "paused":
                return state
    finally:
        bar.close()


def _run_to_end(engine, online, run_id, desc):
    """Start the run, follow it, pause it on Ctrl-C (then re-raise); returns the final state."""
    engine.start(run_id)
    try:
        return _acquire_bar(engine, online, run_id, desc)
    except KeyboardInterrupt:
        if engine.is_active(run_id):
            try:
                engine.pause(run_id, timeout=10.0)
            except Exception:
                pass
        raise


def _add_acquire(sub):
    from .acquisition.estimate import DEFAULT_EXPOSURE_MS

    p = sub.add_parser("acquire", help="measure a plan on a rig, reconstructing online",
                       description="Run a plan on a rig (SerialRig, protocol v1) into a SQLite sample store, "
                                   "with an online reconstruction and its held-out error estimate on the "
                                   "progress bar. Ctrl-C pauses the run; --run ID goes on with it later, at "
                                   "its first unmeasured entry.")
    p.add_argument("--device", required=True, metavar="URL",
                   help="the rig's port: socket://HOST:PORT, /dev/ttyUSB0, a pty path")
    p.add_argument("--plan", type=Path, metavar="PLAN.json", help="the plan to measure (gonio plan)")
    p.add_argument("--db", type=Path, required=True, metavar="FILE", help="SQLite sample store (created if new)")
    p.add_argument("--run", type=_positive_int, metavar="ID",
                   help="go on with this run of the store (paused, failed or interrupted) instead of a new one")
    p.add_argument("--exposure", type=_positive_float, default=None, metavar="MS",
                   help="exposure of a reading and of the lamp reference in ms (default: the plan's, "
                        f"{DEFAULT_EXPOSURE_MS:g} unless the plan names another)")
    p.add_argument("--every", type=_positive_int, default=5000, metavar="K",
                   help="reconstruct online every K readings (default 5000)")
    p.add_argument("--reference", metavar="NAME|PATH.binary",
                   help="ground truth to score the final table against (a built-in material or a table)")
    p.add_argument("-o", "--output", metavar="TABLE.binary", help="write the final table (MERL .binary)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: run, state, readings, seconds, readings_per_s, error "
                        "estimate, metrics (with --reference), table")
    p.set_defaults(func=_cmd_acquire)


def _cmd_acquire(args):
    import time

    from .acquisition.engine import RunEngine
    from .acquisition.online import OnlineReconstruction
    from .acquisition.plan import Plan
    from .acquisition.plan_file import PlanError
    from .acquisition.run_errors import DeviceBusy, EngineError
    from .acquisition.store import Store

    _check_output(args.output)
    if (args.plan is None) == (args.run is None):
        raise UsageError("give either --plan PLAN.json (a new run) or --run ID (go on with one)")
    try:
        plan = Plan.load(args.plan) if args.plan is not None else None
    except PlanError as error:
        raise UsageError(f"{args.plan}: {error}") from None
    store = Store(args.db)
    store.mark_interrupted()
    options = {} if args.exposure is None else {"exposure_ms": args.exposure}
    if args.run is None:
        plan_id = store.add_plan(plan.to_dict())
        run_id = store.create_run(plan_id, args.device, reference=args.reference, options=options)
    else:
        run_id = args.run
        run = store.get_run(run_id)
        if run is None:
            raise UsageError(f"{args.db}: no run {run_id}")
    engine = RunEngine(store)
    online = OnlineReconstruction(store, run_id, every=args.every, output=args.output,
                                  reference=args.reference).attach(engine).start()
    t0 = time.perf_counter()
    try:
        state = _run_to_end(engine, online, run_id, f"run {run_id}")
    except (DeviceBusy, EngineError) as error:
        online.stop()
        raise UsageError(str(error)) from None
    except KeyboardInterrupt:
        online.stop()
        print(f"{PROG}: run {run_id} paused; go on with: gonio acquire --device {args.device} --db {args.db} "
              f"--run {run_id}", file=sys.stderr)
        raise
    seconds = time.perf_counter() - t0
    progress = engine.progress(run_id)
    if state == "completed":
        online.wait_final()
    else:
        online.stop()
    run = store.get_run(run_id)
    status = online.status()
    record = {"run": run_id, "state": state, "reason": run.get("reason"), "readings": progress["done"],
              "planned": progress["planned"], "seconds": seconds,
              "readings_per_s": progress["session_readings"] / seconds if seconds > 0 else None,
              "error_estimate": status["error_estimate"], "metrics": status["metrics"],
              "table": status["final_path"]}
    if args.json:
        _print_json(record)
    else:
        print(f"run {run_id}: {state}, {progress['done']:,} of {progress['planned']:,} readings in {seconds:.1f} s")
        if run.get("reason"):
            print(f"  reason: {run['reason']}")
        last = status["error_estimate"]
        if last and last.get("log_rmse") is not None:
            print(f"held-out log error {last['log_rmse']:.4f} at {last['readings']:,} readings")
        if status["metrics"]:
            print("\n".join(_metric_lines(status["metrics"])))
        if status["final_path"]:
            print(f"wrote {status['final_path']}")
    if state != "completed":
        raise UsageError(f"run {run_id} ended {state}"
                         + (f": {run.get('reason')}" if run.get("reason") else ""))


def _add_demo(sub):
    from .acquisition.estimate import DEFAULT_EXPOSURE_MS

    p = sub.add_parser("demo", help="the main job: measure a simulated rig at 5 %% and reconstruct it online",
                       description="Start the simulator (gonio sim --speed 0) for a material, plan a sparse "
                                   "run, measure it over the serial protocol into a SQLite store, reconstruct "
                                   "the table online and write the table, a comparison picture against the "
                                   "truth and a report to --out; print the metrics against the truth.",
                       epilog=JSON_NOTE)
    p.add_argument("--material", default="glossy-plastic", metavar="NAME|PATH",
                   help="a built-in material (" + ", ".join(_builtin_names()) + ") or a MERL .binary table "
                        "(default glossy-plastic)")
    p.add_argument("--rate", type=_rate, default=0.05, help="share of the valid cells to measure (default 0.05)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the plan's draw (default 0)")
    p.add_argument("--exposure", type=_positive_float, default=None, metavar="MS",
                   help=f"exposure of a reading in ms (default {DEFAULT_EXPOSURE_MS:g})")
    p.add_argument("--every", type=_positive_int, default=None, metavar="K",
                   help="reconstruct online every K readings (default: four times per run)")
    p.add_argument("--out", type=Path, default=Path("gonio-demo"), metavar="DIR",
                   help="folder of the store, table, picture and report (default ./gonio-demo)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: render_psnr, paper_psnr, log_rmse, readings, seconds, table, ...")
    p.set_defaults(func=_cmd_demo)


def _demo_report(record, plan_summary, history):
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
              f"- exposure {record['exposure_ms']:g} ms; saturated readings taken again at a quarter of "
              f"the exposure: {record['saturation_retries']:,} retries",
              "", "## Online reconstruction", "",
              "Held-out error estimate (5 % of the measured cells kept out of each intermediate "
              "reconstruction; no ground truth used):", "",
              "| version | readings | held-out log RMS | held-out render-like PSNR | seconds |",
              "|---:|---:|---:|---:|---:|"]
    for h in history:
        psnr = "–" if h.get("psnr") is None else f"{h['psnr']:.2f} dB"
        err = "–" if h.get("log_rmse") is None else f"{h['log_rmse']:.4f}"
        lines.append(f"| {h['version']} | {h['readings']:,} | {err} | {psnr} | {h['seconds']:.2f} |")
    lines += ["", f"Final table from all readings: {record['final_reconstruction_seconds']:.1f} s, "
                  f"`{Path(record['table']).name}`.", "",
              "## Against the truth (EVALUATION.md)", ""]
    lines += [f"- {line}" for line in _metric_lines(record)]
    lines += ["", f"Total: {record['seconds']:.1f} s. Picture: `{Path(record['png']).name}`.", ""]
    return "\n".join(lines)


def _cmd_demo(args):
    import contextlib
    import threading
    import time

    from .acquisition.background import background
    from .acquisition.engine import RunEngine
    from .acquisition.online import OnlineReconstruction
    from .acquisition.planner import make_plan
    from .acquisition.store import Store
    from .devices.rig_model import RigModel
    from .reconstruction.pictures import comparison_png
    from .sim.launch import SimulatorStartError, start_simulator, stop_simulator

    t_start = time.perf_counter()
    out = args.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    material = str(args.material)
    name = Path(material).name.removesuffix(".binary")
    db = out / "demo.sqlite"
    for leftover in (db, out / "demo.sqlite-wal", out / "demo.sqlite-shm"):
        leftover.unlink(missing_ok=True)
    table_path, png_path, report_path = out / f"{name}.binary", out / "comparison.png", out / "report.md"

    # The simulator builds its table while we plan; the truth is built in the background of the run.
    results = {}

    def in_background(key, function, low_priority=False):
        def target():
            try:
                with (background() if low_priority else contextlib.nullcontext()):
                    results[key] = function()
            except BaseException as error:
                results[key + "_error"] = error
        thread = threading.Thread(target=target, daemon=True)
        thread.start()
        return thread

    def truth_table():
        truth_thread.join()
        if "truth_error" in results:
            raise results["truth_error"]
        return results["truth"]

    from .reconstruction.materials import BUILTIN

    if material.endswith(".binary"):
        if not Path(material).is_file():
            raise UsageError(f"{material}: no such file")
    elif material not in BUILTIN:
        raise UsageError(f"unknown material {material!r}: give a built-in ({', '.join(BUILTIN)}) "
                         "or a MERL file NAME.binary")
    sim_thread = in_background("sim", lambda: start_simulator(material, "--speed", "0"))
    rig = RigModel.default()
    plan_options = {} if args.exposure is None else {"exposure_ms": args.exposure}
    plan = make_plan(args.rate, args.seed, rig=rig, **plan_options)
    exposure = plan.exposure_ms
    sim_thread.join()
    if "sim_error" in results:
        if isinstance(results["sim_error"], SimulatorStartError):
            raise UsageError(f"the simulator did not start: {results['sim_error']}")
        raise results["sim_error"]
    proc, url = results["sim"]
    try:
        store = Store(db)
        plan_id = store.add_plan(plan.to_dict())
        run_id = store.create_run(plan_id, url, reference=material)
        planned = len(plan)
        every = args.every or max(1000, -(-planned // 4))
        engine = RunEngine(store, rig=rig)
        # no last held-out estimate at the end (a preview's time more): the truth scores the final table
        online = OnlineReconstruction(store, run_id, every=every, output=table_path, reference=truth_table,
                                      final_estimate=False).attach(engine).start()
        truth_thread = in_background("truth", lambda: _sim_table(material), low_priority=True)
        t_acquire = time.perf_counter()
        state = _run_to_end(engine, online, run_id, f"demo {name}")
        acquisition_seconds = time.perf_counter() - t_acquire
        progress = engine.progress(run_id)
    finally:
        stop_simulator(proc)
    if state != "completed":
        online.stop()
        run = store.get_run(run_id)
        raise UsageError(f"the demo run ended {state}: {run.get('reason')}")
    t_final = time.perf_counter()
    table = online.wait_final()
    t_picture = time.perf_counter()
    metrics = online.metrics
    title = (f"{name}: online fast reconstruction, {common.percent(args.rate)} plan "
             f"({progress['done']:,} readings from the simulated rig)")
    comparison_png(truth_table(), table, png_path, metrics=metrics, title=title)
    seconds = time.perf_counter() - t_start
    timings = {"setup": t_acquire - t_start, "acquisition": acquisition_seconds,
               "final_reconstruction": t_picture - t_final, "picture": time.perf_counter() - t_picture}
    record = {**metrics, "readings": progress["done"], "seconds": seconds, "table": str(table_path),
              "png": str(png_path), "report": str(report_path), "db": str(db), "run": run_id,
              "state": state, "planned": planned, "material": name, "rate": args.rate, "seed": args.seed,
              "device": url, "acquisition_seconds": acquisition_seconds,
              "readings_per_s": progress["session_readings"] / acquisition_seconds,
              "final_reconstruction_seconds": online.final_seconds,
              "exposure_ms": exposure,
              "saturation_retries": progress["saturation_retries"],
              "error_estimate": (online.history or [None])[-1], "timings": timings, "command": args.command}
    plan_summary = plan.summary() if hasattr(plan, "summary") else {"entries": planned}
    report_path.write_text(_demo_report(record, plan_summary, online.history), encoding="utf-8")
    if args.json:
        _print_json(record)
        return
    print(f"{name}: {progress['done']:,} readings ({common.percent(args.rate)} plan) in {acquisition_seconds:.1f} s "
          f"({record['readings_per_s']:.0f}/s), total {seconds:.1f} s")
    print("\n".join(_metric_lines(metrics)))
    for path in (table_path, png_path, report_path):
        print(f"wrote {path}")


# --------------------------------------------------------------------------- main

#: Registration functions of the subcommands, in the order ``gonio --help`` lists them.
def _add_rig(sub):
    p = sub.add_parser("rig", help="a rig's axes and which valid cells it cannot reach",
                       description="Load a rig geometry file (default: the reference rig) and report its axes "
                                   "and how many valid MERL cells it can reach, and why the others not.")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig geometry file (default the reference rig)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_rig)


def _cmd_rig(args):
    from .devices.rig_file import RigConfigError
    from .devices.rig_model import RigModel

    try:
        rig = RigModel.load(args.rig) if args.rig else RigModel.default()
    except RigConfigError as error:
        raise UsageError(str(error)) from None
    report = rig.unreachable_report()
    if args.json:
        _print_json({"rig": rig.as_dict(), "cells": report})
        return
    print(f"{rig.as_dict().get('name') or 'rig'}: settle {rig.as_dict()['settle_time']:g} s, "
          f"arms at least {rig.as_dict()['min_arm_angle']:g} deg apart")
    for name, axis in rig.as_dict()["axes"].items():
        print(f"  {name:17s} {axis['min']:7.1f} .. {axis['max']:6.1f} deg, "
              f"{axis['speed']:5.1f} deg/s, {axis['accel']:5.1f} deg/s^2")
    valid = report["valid"]
    print(f"valid cells {valid:,}: reachable {report['reachable']:,} ({report['reachable'] / valid:.1%}), "
          f"unreachable {report['unreachable']:,}")
    print(f"  beyond the elevation limits (grazing) {report['grazing']:,}; arms too close (shadow) "
          f"{report['blocked']:,}; azimuth range {report['azimuth_range']:,}")


# --------------------------------------------------------------------------- plan


def _add_plan(sub):
    from .acquisition.estimate import DEFAULT_EXPOSURE_MS, READOUT_MS

    p = sub.add_parser(
        "plan", help="plan a sparse measurement run: cells, order, arm angles, duration",
        description="Draw round(RATE x valid cells) cells per block, drop the ones the rig cannot reach (the "
                    "reconstruction fills them in), order the rest to cut arm travel, give each its arm angles "
                    "and write the plan file (JSON, documented in gonio/acquisition/plan.py; a person may edit "
                    "it). Prints the cells planned and unreachable, the estimated duration of the plan and of "
                    "measuring every reachable cell on the same rig, and the travel the ordering saves against "
                    "a random order.",
        epilog=f"Duration = moves from the home pose (rig model move times, settle included) + (exposure + "
               f"{READOUT_MS:g} ms readout) per reading; homing and calibration not included.")
    p.add_argument("--rate", type=_rate, required=True,
                   help="fraction of the valid cells to measure, in (0, 1] (e.g. 0.05 or 5%%)")
    p.add_argument("--block", type=_block, default=None, metavar="AxBxC",
                   help="block shape of the per-block draw (default 10x10x10)")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig geometry file (default the reference rig)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the draw (default 0)")
    p.add_argument("--exposure", type=_positive_float, default=DEFAULT_EXPOSURE_MS, metavar="MS",
                   help=f"exposure of each reading in ms (default {DEFAULT_EXPOSURE_MS:g})")
    p.add_argument("-o", "--output", metavar="PLAN.json", required=True, help="plan file to write")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the plan without its entries, and the file written")
    p.set_defaults(func=_cmd_plan)


def _cmd_plan(args):
    from .acquisition.estimate import format_duration
    from .acquisition.planner import make_plan
    from .devices.rig_file import RigConfigError
    from .devices.rig_model import RigModel
    from .reconstruction.sampling import DEFAULT_BLOCK

    _check_output(args.output)
    try:
        rig = RigModel.load(args.rig) if args.rig else RigModel.default()
    except RigConfigError as error:
        raise UsageError(str(error)) from None
    block = args.block or DEFAULT_BLOCK
    try:
        plan = make_plan(args.rate, seed=args.seed, block=block, rig=rig, exposure_ms=args.exposure)
    except ValueError as error:
        raise UsageError(str(error)) from None
    plan.save(args.output)
    if args.json:
        summary = plan.summary()
        summary["output"] = str(args.output)
        _print_json(summary)
        return
    c, t = plan.counts, plan.travel_saved
    moves = t["planned_seconds"]
    print(f"{rig.name}: {common.percent(args.rate)} of {c['valid']:,} valid cells = {c['sampled']:,} sampled "
          f"(seed {args.seed}, blocks {'x'.join(map(str, block))})")
    print(f"cells planned      {c['planned']:,}")
    print(f"cells unreachable  {c['unreachable']:,} ({c['unreachable'] / c['sampled']:.1%} of the sampled; "
          "the reconstruction fills them in)")
    print(f"estimated duration {format_duration(plan.estimated_seconds)} (moves {format_duration(moves)}, "
          f"readings {format_duration(plan.estimated_seconds - moves)} at {plan.reading_seconds() * 1000:g} ms each)")
    print(f"full-grid run      {format_duration(plan.full_grid_seconds)} (every reachable valid cell, serpentine "
          f"order, same rig; {plan.full_grid_seconds / plan.estimated_seconds:.0f}x the plan)")
    print(f"travel saved       {format_duration(t['seconds'])} of moves ({t['fraction']:.0%}) against a random "
          f"order of the same cells ({format_duration(t['random_order_seconds'])} of moves)")
    print(f"wrote {args.output}")



# --------------------------------------------------------------------------- serve


def _port(text):
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port {text!r} is not an integer in 0..65535 (0: any free port)")
    return value


def _add_serve(sub):
    p = sub.add_parser(
        "serve", help="run the REST API (FastAPI + uvicorn) over a sample store",
        description="Serve the REST API: register rigs (a port URL or a simulator the service launches), make "
                    "plans, create, start, pause, resume and abort runs, follow their progress and events, and "
                    "download readings, the reconstructed table and renders. On start, runs a dead service left "
                    "running are marked interrupted (POST /runs/ID/resume goes on with them) and simulator "
                    "devices are relaunched. SIGINT or SIGTERM stops gracefully: runs are left interrupted "
                    "(resumable) and the simulators the service launched are stopped.",
        epilog="Auth: POST (and PUT, PATCH, DELETE) need 'Authorization: Bearer TOKEN'; the token is $GONIO_TOKEN, "
               "else the file DB.token next to the store, created (mode 0600) and printed on the first start. "
               "GETs are open. API documentation at /docs, the schema at /openapi.json.")
    p.add_argument("--db", type=Path, required=True, metavar="FILE", help="SQLite sample store (created if new)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=_port, default=8000, help="port (default 8000; 0: any free port)")
    p.add_argument("--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug"),
                   help="uvicorn's log level (default warning)")
    p.add_argument("--access-log", action="store_true", help="log every request")
    p.set_defaults(func=_cmd_serve)


def _cmd_serve(args):
    from .api.server import serve

    db = Path(args.db)
    if db.is_dir():
        raise UsageError(f"{db}: is a folder; give the store's file name")
    if not db.parent.is_dir():
        raise UsageError(f"{db}: folder {db.parent} does not exist")
    from .acquisition.store import StoreError

    try:
        serve(db, host=args.host, port=args.port, log_level=args.log_level, access_log=args.access_log)
    except StoreError as error:
        raise UsageError(str(error)) from None


COMMANDS = (_add_render, _add_eval, _add_trial, _add_bench, _add_sim, _add_rig, _add_plan, _add_acquire, _add_demo,
            _add_serve)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Sparse BRDF acquisition reconstructed by compressive sensing.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command_name", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def _error(message) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def main(argv=None) -> int:
    """Run ``gonio`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    from .reconstruction.merl import MerlFormatError

    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    try:
        args = build_parser().parse_args(argv)
        args.command = shlex.join([PROG, *argv])
        args.func(args)
    except (UsageError, MerlFormatError, common.BenchError) as error:
        return _error(error)
    except OSError as error:
        where = f"{error.filename}: " if error.filename else ""
        return _error(f"{where}{error.strerror or error}")
    except KeyboardInterrupt:
        hint = ""
        if getattr(args, "bench", None):
            hint = f"; the results so far are in {args.out}, run the same command with --resume to go on"
        print(f"{PROG}: interrupted{hint}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
