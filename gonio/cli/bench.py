"""``gonio bench``: the reproducible benchmarks, each writing NAME.json and NAME.md.

Each benchmark is one ``add_bench_<name>`` function registering its parser
under ``gonio bench`` and one ``cmd_bench_<name>`` function calling
``gonio.bench.<name>.run`` and printing its verdicts; the benchmarks
themselves live in :mod:`gonio.bench`.
"""

from __future__ import annotations

from pathlib import Path

from ..bench import common
from . import options
from .options import print_json


def add_bench(sub):
    p = sub.add_parser("bench", help="run a benchmark and write its report to benchmarks/results/",
                       description="Reproducible benchmarks. Each writes NAME.json (every trial; inf as "
                                   "null) and NAME.md (the report) into --out, rewritten after every trial "
                                   "so an interrupted run leaves a partial report; --resume skips the "
                                   "trials already recorded. See benchmarks/README.md.")
    benches = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    from .bench_prior import add_bench_prior

    for add in (add_bench_paper_table, add_bench_generalisation, add_bench_paper_blocks, add_bench_rig,
                add_bench_service, add_bench_sim_quality, add_bench_prior, add_bench_prior_speed, add_bench_export,
                add_bench_bluesky):
        add(benches)


def _common_bench_options(p, tables=True):
    if tables:
        p.add_argument("--merl-dir", type=Path, default=None, metavar="DIR",
                       help="folder of <material>.binary tables; missing ones are written there from the "
                            f"shipped materials (default ${common.MERL_DIR_VAR}, else {common.cache_root()}/merl)")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.add_argument("--resume", action="store_true", help="keep the trials already in the JSON file")


def _print_outputs(out, name):
    for suffix in ("md", "json"):
        print(f"wrote {Path(out) / f'{name}.{suffix}'}")


def add_bench_paper_table(benches):
    p = benches.add_parser(
        "paper-table", help="fast vs paper vs the seed's published figures, with the targets",
        description="For each material, rate and seed: fast and paper on the same samples, the three "
                    "metrics and the reconstruction time; then a speed check (fast and paper 3 times "
                    "each at 5 % on dark-red-paint, alternating) and a memory check (peak RSS of a fresh "
                    "process running one fast 5 % reconstruction); PASS/FAIL for each target. Slow: paper takes "
                    "a minute or more per trial.")
    p.add_argument("--rates", type=options.rate, nargs="+", default=list(common.PROTOCOL_RATES), metavar="RATE",
                   help="sampling rates (default " + " ".join(f"{r:g}" for r in common.PROTOCOL_RATES) + ")")
    p.add_argument("--seeds", type=options.seeds, default=1, metavar="N", help="seeds 0..N-1 (default 1)")
    p.add_argument("--materials", nargs="+", default=list(common.SEED_MATERIALS), metavar="NAME",
                   help="materials (default the seed's six)")
    p.add_argument("--remeasure-speed", action="store_true",
                   help="with --resume: time the speed and memory checks again (paper included) "
                        "instead of reusing the table's trial times")
    _common_bench_options(p)
    p.set_defaults(func=cmd_bench_paper_table)


def cmd_bench_paper_table(args):
    from ..bench import paper_table

    data = paper_table.run(merl_dir=args.merl_dir or common.default_merl_dir(), rates=args.rates,
                           seeds=args.seeds, materials=args.materials, out=args.out, command=args.command,
                           resume=args.resume,
                           remeasure_speed=args.remeasure_speed)
    for t in data["targets"]:
        print(f"({t['id']}) {paper_table._status(t['passed'], t['complete'])}: {t['target']}: {t['detail']}")
    _print_outputs(args.out, paper_table.NAME)


def add_bench_generalisation(benches):
    p = benches.add_parser(
        "generalisation", help="fast on every material of the MERL, RGL and Nielsen sets",
        description="Run fast at one rate (seed 0) on every material of each database, generating missing "
                    "tables of the shipped fits into the cache; report min / median / max of metric 1, "
                    "the worst materials, how many fall under 40 dB, and the time per material.")
    p.add_argument("--db", nargs="+", choices=common.DATABASES, default=list(common.DATABASES),
                   help="databases (default all three)")
    p.add_argument("--rate", type=options.rate, default=0.05, help="sampling rate (default 0.05)")
    p.add_argument("--cache", type=Path, default=None, metavar="DIR",
                   help=f"root of the table cache; tables go to DIR/<db> (default {common.cache_root()})")
    p.add_argument("--limit", type=options.positive_int, default=None, metavar="N",
                   help="only the first N materials of each database")
    _common_bench_options(p, tables=False)
    p.set_defaults(func=cmd_bench_generalisation)


def cmd_bench_generalisation(args):
    from ..bench import generalisation

    data = generalisation.run(dbs=args.db, rate=args.rate, cache=args.cache, limit=args.limit, out=args.out,
                              command=args.command, resume=args.resume)
    for db, s in data["summary"].items():
        print(f"{db}: {s['materials']} materials, metric 1 min {common.fmt(s['render_psnr_min'])} / median "
              f"{common.fmt(s['render_psnr_median'])} / max {common.fmt(s['render_psnr_max'])} dB, "
              f"{s['under_40_db']} under 40 dB; worst: {', '.join(s['worst'])}")
    _print_outputs(args.out, generalisation.NAME)


def add_bench_paper_blocks(benches):
    from ..bench import paper_blocks

    p = benches.add_parser(
        "paper-blocks", help="the paper baseline at several block shapes",
        description="Run the paper method at several block shapes (each used both to draw the samples per "
                    "block and to reconstruct) and report metrics 1-3 and the time, documenting the "
                    "baseline's block choice.")
    p.add_argument("--materials", nargs="+", default=list(paper_blocks.DEFAULT_MATERIALS), metavar="NAME",
                   help="materials (default " + " ".join(paper_blocks.DEFAULT_MATERIALS) + ")")
    p.add_argument("--rate", type=options.rate, default=paper_blocks.DEFAULT_RATE, help="sampling rate (default 0.05)")
    p.add_argument("--blocks", type=options.block, nargs="+", default=list(paper_blocks.DEFAULT_BLOCKS),
                   metavar="AxBxC", help="block shapes (default "
                   + " ".join("x".join(map(str, b)) for b in paper_blocks.DEFAULT_BLOCKS) + ")")
    p.add_argument("--seeds", type=options.seeds, default=1, metavar="N", help="seeds 0..N-1 (default 1)")
    _common_bench_options(p)
    p.set_defaults(func=cmd_bench_paper_blocks)


def cmd_bench_paper_blocks(args):
    from ..bench import paper_blocks

    paper_blocks.run(merl_dir=args.merl_dir or common.default_merl_dir(), materials=args.materials,
                     rate=args.rate, blocks=args.blocks, seeds=args.seeds, out=args.out, command=args.command,
                     resume=args.resume)
    _print_outputs(args.out, paper_blocks.NAME)


def add_bench_sim_quality(benches):
    from ..bench import sim_quality
    from ..bench import sim_quality_report as report

    p = benches.add_parser(
        "sim-quality", help="gonio demo on the seed and built-in materials, scored against the clean tables",
        description="For each material, one gonio demo --material TABLE in a fresh process (simulator with "
                    "its default noise, a plan on the reference rig with the default exposure policy, "
                    "acquisition over the serial protocol into SQLite, online fast reconstruction), scored "
                    "against the clean table, beside a noise-free trial on the same reachable cells and the "
                    "run's own estimate. Then the same demo with lamp drift, the exposure policies on a "
                    "tuning material (Metric 1 against rig hours), the six seeds at exposure budgets of 1.15x "
                    "to 3x (gonio trial's in-process run of the same readings), and the README's gonio demo timed "
                    f"--demo-runs times. Targets: every row within {report.TARGET_GAP_DB:g} dB of the "
                    f"noise-free reachable trial and its estimate within {report.TARGET_ESTIMATE_DB:g} dB of "
                    f"the truth; the default plan at most {report.TARGET_TIME_RATIO:g}x the fixed 10 ms plan's "
                    f"rig time; drift within {report.TARGET_DRIFT_DB:g} dB; Metric 1 of "
                    f"{report.TARGET_MATERIAL} >= {report.TARGET_DB:g} dB; every demo under "
                    f"{report.TARGET_DEMO_SECONDS:g} s.")
    p.add_argument("--demo-runs", type=options.non_negative_int, default=sim_quality.DEFAULT_DEMO_RUNS, metavar="N",
                   help=f"fresh default demos to time (default {sim_quality.DEFAULT_DEMO_RUNS}; 0 skips)")
    p.add_argument("--rate", type=options.rate, default=sim_quality.DEFAULT_RATE,
                   help=f"share of the valid cells to plan (default {sim_quality.DEFAULT_RATE:g})")
    p.add_argument("--materials", nargs="+", default=list(sim_quality.DEFAULT_MATERIALS), metavar="NAME",
                   help="materials: seed table names or built-in names (default the seed's six and the "
                        "built-ins)")
    _common_bench_options(p)
    p.set_defaults(func=cmd_bench_sim_quality)


def cmd_bench_sim_quality(args):
    from ..bench import sim_quality

    data = sim_quality.run(merl_dir=args.merl_dir or common.default_merl_dir(), rate=args.rate,
                           materials=args.materials, out=args.out, command=args.command, resume=args.resume,
                           demo_runs=args.demo_runs)
    for r in data["results"]:
        print(f"{r['material']}: metric 1 {common.fmt(r['render_psnr'])} dB (estimated "
              f"{common.fmt(r.get('estimated_render_psnr'))}), metric 2 {common.fmt(r['paper_psnr'])} dB, "
              f"metric 3 {common.fmt(r['log_rmse'], '.4f')}")
    for target in data["targets"].values():
        print(f"{target['target']}: {common.verdict(target['passed'])}")
    _print_outputs(args.out, sim_quality.NAME)


def add_bench_rig(benches):
    from ..bench import rig

    p = benches.add_parser(
        "rig", help="move + measure round trips per second of SerialRig against the simulator",
        description="Start a fresh simulator (gonio sim --speed 0) over a socket, then over a pty; connect "
                    "SerialRig, home, and time N cycles of move_to (alternating reachable poses) + measure. "
                    f"Target: at least {rig.TARGET:.0f} round trips per second over the socket.")
    p.add_argument("--round-trips", type=options.positive_int, default=rig.DEFAULT_ROUND_TRIPS, metavar="N",
                   help=f"timed move + measure cycles per transport (default {rig.DEFAULT_ROUND_TRIPS})")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {socket_round_trips_per_s, pty_round_trips_per_s, ...}")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.set_defaults(func=cmd_bench_rig)


def cmd_bench_rig(args):
    from ..bench import rig
    from ..devices.base import DeviceError

    try:
        data = rig.run(round_trips=args.round_trips, out=args.out, command=args.command)
    except DeviceError as error:
        raise common.BenchError(f"the rig bench failed: {str(error).splitlines()[0]}") from None
    if args.json:
        print_json({"socket_round_trips_per_s": data["socket_round_trips_per_s"],
                     "pty_round_trips_per_s": data["pty_round_trips_per_s"],
                     "round_trips": args.round_trips, "target_passed": data["target_passed"]})
        return
    for r in data["results"]:
        print(f"{r['transport']}: {r['round_trips']} round trips in {r['seconds']:.2f} s = "
              f"{r['round_trips_per_s']:.0f} round trips/s ({r['mean_round_trip_ms']:.3f} ms each)")
    status = "PASS" if data["target_passed"] else "FAIL"
    print(f"{status}: at least {rig.TARGET:.0f} round trips/s over the socket")
    _print_outputs(args.out, rig.NAME)


def add_bench_service(benches):
    from ..bench import service

    p = benches.add_parser(
        "service", help="readings per second through the REST API, unloaded and under pollers and event streams",
        description="Start gonio serve and a simulator (--speed 0, socket), create and start a run through the HTTP "
                    f"API, --pairs times: unloaded ({service.UNLOADED_POLLERS} poller), then loaded (--pollers "
                    "polling GET /runs/ID and --streams server-sent-event streams) while it measures and reconstructs "
                    "online. Targets, on the medians over the pairs: at least "
                    f"{service.TARGET_READINGS_PER_S:.0f} readings stored per second end to end, "
                    f"under load poll p99 at most {service.TARGET_POLL_P99_MS:.0f} ms and at least "
                    f"{service.TARGET_RATE_RATIO:.0%} of the unloaded rate, every stream gets every event.")
    p.add_argument("--material", default=service.DEFAULT_MATERIAL, metavar="NAME|PATH",
                   help=f"the simulator's material (default {service.DEFAULT_MATERIAL})")
    p.add_argument("--rate", type=options.rate, default=service.DEFAULT_RATE, help="the plan's rate (default 0.05)")
    p.add_argument("--pollers", type=options.positive_int, default=service.DEFAULT_POLLERS, metavar="N",
                   help=f"concurrent pollers of the loaded run (default {service.DEFAULT_POLLERS})")
    p.add_argument("--streams", type=options.non_negative_int, default=service.DEFAULT_STREAMS, metavar="N",
                   help=f"event streams of the loaded run (default {service.DEFAULT_STREAMS})")
    p.add_argument("--interval", type=options.non_negative_float, default=service.DEFAULT_INTERVAL, metavar="S",
                   help=f"seconds between two polls of a poller (default {service.DEFAULT_INTERVAL:g})")
    p.add_argument("--pairs", type=options.positive_int, default=service.DEFAULT_PAIRS, metavar="N",
                   help=f"unloaded-then-loaded pairs to measure (default {service.DEFAULT_PAIRS}); the verdicts are on "
                        "their medians")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {unloaded: {readings_per_s, poll_p99_ms, ...}, loaded: {...} (the "
                        "median pair), pairs: [...], medians: {...}, rate_ratio, target_passed, ...}")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.set_defaults(func=cmd_bench_service)


def cmd_bench_service(args):
    from ..bench import service
    from ..reconstruction.materials import check_material

    check_material(args.material)  # before a server and a simulator start for it
    data = service.run(material=args.material, rate=args.rate, pollers=args.pollers, interval=args.interval,
                       streams=args.streams, pairs=args.pairs, out=args.out, command=args.command)
    keys = ("readings_per_s", "poll_p50_ms", "poll_p99_ms", "poll_max_ms", "poll_p99_reconstructing_ms",
            "poll_p99_final_ms", "readings", "acquisition_seconds", "polls_acquiring", "poll_failures",
            "streams_failed", "stream_events_missed", "stream_lag_p50_ms", "metrics")
    if args.json:
        print_json({"unloaded": {key: data["unloaded"][key] for key in keys},
                    "loaded": {key: data["loaded"][key] for key in keys},
                    **{key: data[key] for key in ("pairs", "medians", "rate_ratio", "target_f_passed",
                                                  "target_passed")}})
        return
    for phase in ("unloaded", "loaded"):
        d = data[phase]
        print(f"{phase} (the median pair): {d['readings']:,} readings in {d['acquisition_seconds']:.1f} s = "
              f"{d['readings_per_s']:.0f} readings/s; {d['polls_acquiring']:,} polls by {d['pollers']} pollers, p50 "
              f"{common.fmt(d['poll_p50_ms'], '.1f')} ms, p99 {common.fmt(d['poll_p99_ms'], '.1f')} ms, max "
              f"{common.fmt(d['poll_max_ms'], '.1f')} ms; {d['streams']} streams")
    for n, pair in enumerate(data["pairs"], 1):
        print(f"pair {n}: unloaded {common.fmt(pair['unloaded_readings_per_s'], '.0f')}, loaded "
              f"{common.fmt(pair['loaded_readings_per_s'], '.0f')} readings/s = {common.fmt(pair['rate_ratio'], '.1%')}"
              f"; loaded poll p99 {common.fmt(pair['loaded_poll_p99_ms'], '.1f')} ms")
    print(f"median loaded / unloaded rate {common.fmt(data['rate_ratio'], '.1%')} "
          f"({'PASS' if data['ratio_passed'] else 'FAIL'}: >= {service.TARGET_RATE_RATIO:.0%}); loaded poll p99 "
          f"{'PASS' if data['poll_passed'] else 'FAIL'} (<= {service.TARGET_POLL_P99_MS:.0f} ms); streams "
          f"{'PASS' if data['streams_passed'] else 'FAIL'}; all targets {'PASS' if data['target_passed'] else 'FAIL'}")
    _print_outputs(args.out, service.NAME)


def add_bench_bluesky(benches):
    from ..bench import bluesky

    p = benches.add_parser(
        "bluesky", help="readings per second through a Bluesky RunEngine (brdf_scan, brdf_fly) vs gonio acquire",
        description="Measure one plan --pairs times by gonio acquire, by a bluesky RunEngine running "
                    "gonio.bluesky.plans.brdf_scan on connect_rig's ophyd-async devices and by one running "
                    "brdf_fly on connect_rig's flyer (documents into GonioCallback), alternating, each on a fresh "
                    "gonio sim --speed 0 --no-noise over a socket. Target: a RunEngine path at least "
                    f"{bluesky.TARGET_RATIO:.0%} of gonio acquire's readings per second (medians), every trial "
                    "complete with the same readings. Needs gonio[bluesky].")
    p.add_argument("--rate", type=options.rate, default=bluesky.DEFAULT_RATE,
                   help=f"the plan's rate (default {bluesky.DEFAULT_RATE:g})")
    p.add_argument("--seed", type=options.non_negative_int, default=0, help="the plan's seed (default 0)")
    p.add_argument("--pairs", type=options.positive_int, default=bluesky.DEFAULT_PAIRS, metavar="N",
                   help=f"alternating rounds of the three paths (default {bluesky.DEFAULT_PAIRS})")
    p.add_argument("--material", default=bluesky.DEFAULT_MATERIAL, metavar="NAME|PATH",
                   help=f"the simulator's material (default {bluesky.DEFAULT_MATERIAL})")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {acquire_readings_per_s, bluesky_readings_per_s, "
                        "bluesky-fly_readings_per_s, bluesky_ratio, bluesky-fly_ratio, ratio, target_passed, trials}")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.set_defaults(func=cmd_bench_bluesky)


def cmd_bench_bluesky(args):
    from ..bench import bluesky
    from ..reconstruction.materials import check_material

    check_material(args.material)  # before simulators start for it
    data = bluesky.run(rate=args.rate, seed=args.seed, pairs=args.pairs, material=args.material, out=args.out,
                       command=args.command)
    if args.json:
        print_json({key: data[key] for key in ("acquire_readings_per_s", "bluesky_readings_per_s",
                                                "bluesky-fly_readings_per_s", "bluesky_ratio", "bluesky-fly_ratio",
                                                "ratio", "target_passed", "trials")})
        return
    for t in data["trials"]:
        print(f"pair {t['pair']} {t['path']}: {t['readings']:,} readings in {t['seconds']:.1f} s = "
              f"{common.fmt(t['readings_per_s'], '.0f')} readings/s")
    print(f"medians: acquire {common.fmt(data['acquire_readings_per_s'], '.0f')}/s, bluesky step scan "
          f"{common.fmt(data['bluesky_readings_per_s'], '.0f')}/s = {common.fmt(data['bluesky_ratio'], '.1%')}, "
          f"fly scan {common.fmt(data['bluesky-fly_readings_per_s'], '.0f')}/s = "
          f"{common.fmt(data['bluesky-fly_ratio'], '.1%')} ({common.verdict(data['target_passed'])}: a RunEngine "
          f"path >= {bluesky.TARGET_RATIO:.0%})")
    _print_outputs(args.out, bluesky.NAME)


def add_bench_export(benches):
    from ..bench import export_report as report

    p = benches.add_parser(
        "export", help="issue 14: .bsdf in Mitsuba 3, principled fits of every MERL material, MaterialX/glTF",
        description="For the seed materials: write the RGL .bsdf, render it with Mitsuba 3's measured plugin and "
                    "read it back (targets (a), (d)). For every MERL material: fit the principled model "
                    "(Metric 1 against the table, median and worst), render the fitted parameters with "
                    "Mitsuba's principled plugin against gonio's render of them, and write MaterialX, glTF "
                    "and Mitsuba files, each loaded by its consumer (targets (b), (c)). Targets: .bsdf Metric 1 "
                    f">= {report.TARGET_BSDF_DB:g} dB, Mitsuba within {report.TARGET_AGREEMENT_DB:g} dB of gonio "
                    f"on the fitted parameters, re-imported .bsdf within {report.TARGET_ROUNDTRIP_DB:g} dB. "
                    "Needs Mitsuba 3 (pip install gonio[mitsuba]). About 15 s per material on a loaded 2-core "
                    "machine.")
    p.add_argument("--materials", nargs="+", default=None, metavar="NAME",
                   help="MERL materials to fit (default all 100)")
    p.add_argument("--limit", type=options.positive_int, default=None, metavar="N",
                   help="only the first N of them")
    p.add_argument("--bsdf-materials", nargs="*", default=list(common.SEED_MATERIALS), metavar="NAME",
                   help="MERL materials whose .bsdf export is checked (default the seed's six; none to skip)")
    p.add_argument("--model", choices=("principled", "ggx"), default="principled",
                   help="the fitted model (default principled)")
    p.add_argument("--cells", type=options.positive_int, default=None, metavar="N",
                   help="valid cells per fit (default the fit's default)")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep the written files (.bsdf, .mtlx, .gltf, .xml) in DIR (default: a temporary folder)")
    p.add_argument("--remeasure-bsdf", action="store_true",
                   help="with --resume: measure the .bsdf rows again (after a change of the writer), keep the fits")
    _common_bench_options(p, tables=False)
    p.set_defaults(func=cmd_bench_export)


def cmd_bench_export(args):
    from ..bench import common as bench_common
    from ..bench import export
    from ..bench import export_report as report

    materials = args.materials if args.materials is not None else bench_common.list_materials("merl")
    if args.limit is not None:
        materials = materials[:args.limit]
    data = export.run(fit_materials=materials, bsdf_materials=args.bsdf_materials, model=args.model,
                      cells=args.cells, out=args.out, command=args.command, resume=args.resume, keep=args.keep,
                      remeasure_bsdf=args.remeasure_bsdf)
    for t in data["targets"]:
        print(f"({t['id']}) {report.status(t)}: {t['target']}: {t['detail']}")
    _print_outputs(args.out, export.NAME)


def add_bench_prior_speed(benches):
    from ..bench import prior_speed

    p = benches.add_parser(
        "prior-speed", help="the combined method's time against fast's at 5 %, alternating runs",
        description="Reconstruct each material's 5 % sample --repeats times by fast and by the combined method "
                    "(method prior, the default prior), alternating, one at a time. Target (issue 13 e): the "
                    "combined method no slower than fast (medians).")
    p.add_argument("--materials", nargs="+", default=list(common.SEED_MATERIALS), metavar="NAME",
                   help="materials (default the seed's six, which the default prior was trained without)")
    p.add_argument("--rate", type=options.rate, default=prior_speed.DEFAULT_RATE,
                   help=f"the sampling rate (default {prior_speed.DEFAULT_RATE:g})")
    p.add_argument("--repeats", type=options.positive_int, default=prior_speed.DEFAULT_REPEATS, metavar="N",
                   help=f"runs of each method per material (default {prior_speed.DEFAULT_REPEATS})")
    p.add_argument("--reach", nargs="+", choices=prior_speed.REACHES, default=list(prior_speed.REACHES),
                   help="the samples timed: every cell of the draw (all, the target's) and the cells of it the "
                        "reference rig reaches (reachable); default both")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.set_defaults(func=cmd_bench_prior_speed)


def cmd_bench_prior_speed(args):
    from ..bench import prior_speed
    from ..reconstruction.materials import check_material

    for material in args.materials:
        check_material(material)
    data = prior_speed.run(materials=args.materials, rate=args.rate, repeats=args.repeats,
                           reaches=tuple(dict.fromkeys(args.reach)), out=args.out, command=args.command)
    for reach, m in data["reaches"].items():
        print(f"medians ({reach}): fast {common.fmt(m['fast'], '.2f')} s, prior {common.fmt(m['prior'], '.2f')} s "
              f"= {common.fmt(m['ratio'], '.3f')}x")
    print(f"{common.verdict(data['target_passed'])}: no slower than fast ({data['judged_reach']})")
    _print_outputs(args.out, prior_speed.NAME)
