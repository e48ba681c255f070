"""``gonio bench prior``: the held-out study of the learned prior on a dask cluster (:mod:`gonio.bench.prior_study`).

Registered under ``gonio bench`` by :mod:`.bench`; prints each target's
verdict and where the report went.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..bench import common
from ..bench import prior_study as study
from . import options


def _listed(parse):
    def parse_list(text):
        items = [item.strip() for item in str(text).split(",") if item.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"{str(text)[:40]!r} lists nothing; give comma-separated values")
        try:
            for item in items:
                parse(item)
        except study.StudyError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
        return items
    return parse_list


def _check_choice(allowed, what):
    def check(item):
        if item not in allowed:
            raise study.StudyError(f"{what} {item[:40]!r} is unknown; choose from {', '.join(allowed)}")
    return check


def add_bench_prior(benches):
    p = benches.add_parser(
        "prior", help="held-out study of the learned prior (k-fold over MERL, test on RGL and Nielsen) on dask",
        description="Split the MERL materials into K folds; score each fold's materials with a prior trained on the "
                    "other folds, and the RGL and Nielsen materials with the prior of all MERL, at each budget "
                    "(N optimal cells, rN random cells, or a rate), reach (all valid cells or the reference rig's "
                    "reachable ones) and method. Every prior, optimal design and trial is a task on "
                    "dask.distributed: a local cluster of --workers processes, or --scheduler ADDRESS (workers "
                    "need the same gonio and the table and prior folders at the same paths). Writes prior.json "
                    "and prior.md with issue 13's targets (a)-(e), each PASS, FAIL or INCOMPLETE.")
    p.add_argument("--folds", type=options.positive_int, default=study.DEFAULT_FOLDS, metavar="K",
                   help=f"folds of the MERL materials (default {study.DEFAULT_FOLDS}; at least 2)")
    p.add_argument("--fold-materials", type=options.positive_int, default=None, metavar="N",
                   help="score only the first N materials of each fold (each prior still trains on its whole set)")
    p.add_argument("--materials", nargs="+", default=None, metavar="NAME",
                   help="score only these MERL materials (each held out by its own fold)")
    p.add_argument("--test-db", nargs="*", choices=("rgl", "nielsen"), default=list(study.DEFAULT_TEST_DBS),
                   help="databases scored with the prior of all MERL (default rgl nielsen; none: give no name)")
    p.add_argument("--test-materials", type=options.positive_int, default=None, metavar="N",
                   help="score only the first N materials of each test database")
    p.add_argument("--budgets", type=_listed(study.parse_budget), default=list(study.DEFAULT_BUDGETS),
                   metavar="B,B,...", help="comma-separated budgets: N optimal cells, rN random cells, or a rate "
                   "(default " + ",".join(study.DEFAULT_BUDGETS) + ")")
    p.add_argument("--methods", type=_listed(_check_choice(study.METHODS, "method")), default=list(study.METHODS),
                   metavar="M,M,...", help="comma-separated methods (default " + ",".join(study.METHODS) + ")")
    p.add_argument("--reach", type=_listed(_check_choice(study.REACHES, "reach")), default=list(study.REACHES),
                   metavar="R,R,...", help="comma-separated reaches (default " + ",".join(study.REACHES) + ")")
    p.add_argument("--components", type=options.positive_int, default=study.DEFAULT_COMPONENTS, metavar="K",
                   help=f"components of every prior (default {study.DEFAULT_COMPONENTS})")
    p.add_argument("--seeds", type=options.seeds, default=1, metavar="N",
                   help="seeds 0..N-1 of the random budgets (default 1)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of an existing dask scheduler (e.g. tcp://host:8786); default a local cluster")
    p.add_argument("--workers", type=options.positive_int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: the usable CPUs)")
    p.add_argument("--threads", type=options.positive_int, default=1, metavar="N",
                   help="reconstruction threads of each task (default 1: one worker process per core)")
    p.add_argument("--merl-dir", type=Path, default=None, metavar="DIR",
                   help=f"folder of the MERL tables (default ${common.MERL_DIR_VAR} or {common.cache_root()})")
    p.add_argument("--cache", type=Path, default=None, metavar="DIR",
                   help=f"root of the RGL and Nielsen tables, DIR/<db> (default {common.cache_root()})")
    p.add_argument("--prior-cache", type=Path, default=study.DEFAULT_PRIOR_CACHE, metavar="DIR",
                   help=f"where trained priors are kept and reused (default {study.DEFAULT_PRIOR_CACHE})")
    p.add_argument("--out", type=Path, default=common.DEFAULT_OUT, metavar="DIR",
                   help=f"folder of the results (default {common.DEFAULT_OUT} of the current folder)")
    p.add_argument("--resume", action="store_true", help="keep the trials already in the JSON file")
    p.set_defaults(func=cmd_bench_prior)


def cmd_bench_prior(args):
    from ..bench import prior_report

    data = study.run(folds=args.folds, budgets=args.budgets, methods=args.methods, reaches=args.reach,
                     components=args.components, seeds=args.seeds, test_dbs=args.test_db,
                     fold_materials=args.fold_materials, test_materials=args.test_materials,
                     materials=args.materials, merl_dir=args.merl_dir, cache=args.cache,
                     prior_cache=args.prior_cache, scheduler=args.scheduler, workers=args.workers,
                     threads=args.threads, out=args.out, command=args.command, resume=args.resume)
    for t in data["targets"]:
        print(f"({t['id']}) {prior_report.status(t)}: {t['target']}: {t['detail']}")
    for suffix in ("md", "json"):
        print(f"wrote {Path(args.out) / f'{study.NAME}.{suffix}'}")
