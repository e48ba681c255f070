"""``gonio sim``, ``gonio rig`` and ``gonio plan``: the rig, simulated or described, and plans for it.

``sim`` serves a simulated gonioreflectometer (protocol v1) on a TCP port or
a pty, ``rig`` reports a rig geometry file's axes and reach, and ``plan``
writes a sparse measurement plan (:func:`gonio.acquisition.plan.make_plan`).
"""

from __future__ import annotations

from pathlib import Path

from ..reconstruction.sampling import percent
from . import options
from .options import UsageError, check_output, print_json


def _load_rig(path):
    from ..devices.rig_model import RigModel

    return RigModel.load(path) if path else RigModel.default()


# --------------------------------------------------------------------------- sim


def add_sim(sub):
    from ..reconstruction.sensor_noise import DEFAULT_DARK, DEFAULT_FULL_WELL, DEFAULT_LAMP, DEFAULT_READ_NOISE
    from ..sim.rig import AXIS_SYMBOLS, HOME_TIME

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
                   help="a built-in material (" + ", ".join(options.builtin_names()) + "), a shipped measured "
                        "material (merl/dark-red-paint; gonio materials lists them) or a MERL .binary table")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="socket://HOST:PORT",
                       help="serve on a TCP socket (PORT 0: any free port)")
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    p.add_argument("--rig", type=Path, metavar="RIG.toml",
                   help="rig geometry file (default the reference rig, gonio/devices/default_rig.toml)")
    p.add_argument("--speed", type=options.non_negative_float, default=1.0, metavar="S",
                   help="wall seconds per rig second: 1 real time (default), 0.1 ten times faster, 0 instant")
    p.add_argument("--seed", type=options.non_negative_int, default=0, metavar="N",
                   help="seed of the noise and the faults; the serial number is SIM-<seed> (default 0)")
    p.add_argument("--no-noise", action="store_true", help="exact readings (no shot or read noise)")
    p.add_argument("--read-noise", type=options.non_negative_float, default=DEFAULT_READ_NOISE, metavar="COUNTS",
                   help=f"read noise standard deviation in counts (default {DEFAULT_READ_NOISE:g})")
    p.add_argument("--drift", type=options.finite_float, default=0.0, metavar="FRACTION_PER_HOUR",
                   help="lamp drift: lamp * (1 + drift * rig hours since start) (default 0)")
    p.add_argument("--lamp", type=options.positive_float, default=DEFAULT_LAMP, metavar="COUNTS_PER_MS",
                   help=f"lamp level in counts per ms at gain 1, every channel (default {DEFAULT_LAMP:g})")
    p.add_argument("--corrupt-rate", type=options.probability, default=0.0, metavar="P",
                   help="probability that each reply byte (but the newline) is replaced by another printable one")
    p.add_argument("--drop-rate", type=options.probability, default=0.0, metavar="P",
                   help="probability that a reply is not sent (the request is still executed and cached)")
    p.add_argument("--stall-axis", type=str.upper, choices=AXIS_SYMBOLS, metavar="AXIS",
                   help="inject one stall: the axis (" + ", ".join(AXIS_SYMBOLS) + ") stops halfway through "
                        "its next move after --stall-after moves; STALL latches until RESET or HOME")
    p.add_argument("--stall-after", type=options.non_negative_int, default=None, metavar="N",
                   help="accepted moves before the stall (default 0: the first move of that axis)")
    p.add_argument("--disconnect-after", type=options.positive_int, default=None, metavar="N",
                   help="socket: close each connection after N requests (and accept a new one); pty: go "
                        "deaf for 0.5 s after every N requests")
    p.add_argument("--until-stdin-closes", action="store_true",
                   help="also stop when standard input reaches its end: a launcher holding a pipe to it "
                        "(gonio's own do) takes the simulator down with it, even when it is killed")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args):
    import signal

    from ..reconstruction.materials import material_table
    from ..sim import server
    from ..sim.rig import SimulatedRig

    if args.stall_axis is None and args.stall_after is not None:
        raise UsageError("--stall-after needs --stall-axis (see 'gonio sim --help')")
    if args.listen is not None:
        try:
            host, port = server.parse_listen(args.listen)
        except ValueError as error:
            raise UsageError(str(error)) from None
    rig = _load_rig(args.rig)
    table = material_table(args.material)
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


# --------------------------------------------------------------------------- rig


def add_rig(sub):
    p = sub.add_parser("rig", help="a rig's axes and which valid cells it cannot reach",
                       description="Load a rig geometry file (default: the reference rig) and report its axes "
                                   "and how many valid MERL cells it can reach, and why the others not.")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig geometry file (default the reference rig)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_rig)


def cmd_rig(args):
    rig = _load_rig(args.rig)
    report = rig.unreachable_report()
    if args.json:
        print_json({"rig": rig.as_dict(), "cells": report})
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


def _plan_prior(args):
    """The learned prior of ``--strategy optimal`` (None for a random draw); a UsageError for a bad combination."""
    if args.strategy != "optimal":
        if args.prior is not None:
            raise UsageError("--prior is for --strategy optimal; a random draw does not use a prior")
        if args.criterion != "iopt":
            raise UsageError("--criterion is for --strategy optimal; a random draw has no design criterion")
        return None
    if args.count is None:
        raise UsageError("--strategy optimal takes --count N (e.g. --count 20), not --rate: it is for tiny budgets")
    from ..reconstruction.prior_store import load_prior

    return load_prior(None if args.prior is None else str(args.prior), announce=options.announce)


def add_plan(sub):
    from ..acquisition.estimate import READOUT_MS

    p = sub.add_parser(
        "plan", help="plan a sparse measurement run: cells, order, arm angles, duration",
        description="Draw round(RATE x valid cells) cells (or --count N) per block, drop the ones the rig cannot "
                    "reach (the reconstruction fills them in), or with --strategy optimal choose N cells the rig "
                    "reaches from a learned prior (gonio.reconstruction.optimal), order the rest to cut arm "
                    "travel, give each its arm angles "
                    "and write the plan file (JSON, documented in gonio/acquisition/plan_file.py; a person may edit "
                    "it). Prints the cells planned and unreachable, the estimated duration of the plan and of "
                    "measuring every reachable cell on the same rig, and the travel the ordering saves against "
                    "a random order.",
        epilog=f"Duration = moves from the home pose (rig model move times, settle included) + (exposure + "
               f"{READOUT_MS:g} ms readout) per reading; homing and calibration not included. With --exposure "
               f"auto the readings' part is the policy's budget, a bound the run keeps.")
    from ..acquisition.planner import MAX_OPTIMAL_COUNT, STRATEGIES
    from ..reconstruction.optimal import CRITERIA

    size = p.add_mutually_exclusive_group(required=True)
    size.add_argument("--rate", type=options.rate,
                      help="fraction of the valid cells to measure, in (0, 1] (e.g. 0.05 or 5%%)")
    size.add_argument("--count", type=options.positive_int, metavar="N",
                      help=f"number of cells to measure instead of a rate (optimal: at most {MAX_OPTIMAL_COUNT:,})")
    p.add_argument("--strategy", choices=STRATEGIES, default="random",
                   help="random: a draw per block (default); optimal: the cells that condition a learned "
                        "prior's fit best, among those the rig reaches (with --count and --prior)")
    p.add_argument("--prior", type=Path, metavar="PRIOR.npz",
                   help="the learned prior of --strategy optimal: a file of gonio prior train (default: the "
                        "default prior, trained into the cache on first use)")
    p.add_argument("--criterion", choices=CRITERIA, default="iopt",
                   help="the optimal design's criterion: iopt, the fit's mean prediction variance over the "
                        "table, weighted by the cosines (default; it beat random cells on every tuning material "
                        "at 100 cells), condition (Nielsen et al.'s condition number) or dopt (log det)")
    p.add_argument("--block", type=options.block, default=None, metavar="AxBxC",
                   help="block shape of the per-block draw (default 10x10x10)")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig geometry file (default the reference rig)")
    p.add_argument("--seed", type=options.non_negative_int, default=0, help="seed of the draw (default 0)")
    options.add_exposure_options(p, "auto", "default auto")
    options.add_budget_option(p)
    p.add_argument("-o", "--output", metavar="PLAN.json", required=True, help="plan file to write")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the plan without its entries, and the file written")
    p.set_defaults(func=cmd_plan)


def cmd_plan(args):
    from ..acquisition.estimate import format_duration
    from ..acquisition.exposure import BUDGET_RATIO
    from ..acquisition.planner import make_plan
    from ..reconstruction.sampling import DEFAULT_BLOCK

    check_output(args.output)
    prior = _plan_prior(args)
    rig = _load_rig(args.rig)
    block = args.block or DEFAULT_BLOCK
    try:
        plan = make_plan(args.rate, seed=args.seed, block=block, rig=rig, count=args.count, strategy=args.strategy,
                         prior=prior, prior_name=args.prior.name if args.prior else "default",
                         criterion=args.criterion,
                         **options.exposure_arguments(args))
    except ValueError as error:  # make_plan's own checks are plain ValueErrors
        raise UsageError(str(error)) from None
    plan.save(args.output)
    if args.json:
        summary = plan.summary()
        summary["output"] = str(args.output)
        print_json(summary)
        return
    c, t = plan.counts, plan.travel_saved
    moves = t["planned_seconds"]
    if plan.strategy == "optimal":
        print(f"{rig.name}: {c['sampled']:,} optimal cells of {c['valid']:,} valid cells for the prior "
              f"{plan.prior['name']} ({plan.prior['trained_on']} training materials; criterion "
              f"{plan.prior['criterion']}; candidates seed {args.seed})")
    else:
        print(f"{rig.name}: {percent(plan.rate)} of {c['valid']:,} valid cells = {c['sampled']:,} sampled "
              f"(seed {args.seed}, blocks {'x'.join(map(str, block))})")
    print(f"cells planned      {c['planned']:,}")
    print(f"cells unreachable  {c['unreachable']:,} ({c['unreachable'] / c['sampled']:.1%} of the sampled; "
          "the reconstruction fills them in)")
    if plan.auto_exposure:
        print(f"estimated duration at most {format_duration(plan.estimated_seconds)} (moves "
              f"{format_duration(moves)}, readings at most {format_duration(plan.estimated_seconds - moves)}: "
              f"auto exposure within a budget of {plan.exposure_budget_ms:g} ms of exposure + readout per "
              f"entry, {BUDGET_RATIO:g}x the plan at {plan.exposure_ms:g} ms)")
    else:
        print(f"estimated duration {format_duration(plan.estimated_seconds)} (moves {format_duration(moves)}, "
              f"readings {format_duration(plan.estimated_seconds - moves)} at "
              f"{plan.reading_seconds() * 1000:g} ms each)")
    print(f"full-grid run      {format_duration(plan.full_grid_seconds)} (every reachable valid cell, serpentine "
          f"order, same rig; {plan.full_grid_seconds / plan.estimated_seconds:.0f}x the plan)")
    print(f"travel saved       {format_duration(t['seconds'])} of moves ({t['fraction']:.0%}) against a random "
          f"order of the same cells ({format_duration(t['random_order_seconds'])} of moves)")
    print(f"wrote {args.output}")
