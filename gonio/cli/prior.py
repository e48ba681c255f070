"""``gonio prior``: train a learned prior from the shipped materials, and show what a prior file holds.

::

    gonio prior train --db merl --exclude dark-red-paint chrome-steel -o prior.npz
    gonio prior train --db merl rgl --components 48 -o prior.npz
    gonio prior show prior.npz --json
    gonio prior train --default          # (re)build the default prior in the cache

A prior is a basis of mapped log tables (:mod:`gonio.reconstruction.prior`)
that the methods ``pca`` and ``prior`` use to fill what no reading covers.
Training streams the tables one at a time (about a second each, 1.3 GB of
scratch disk for the 100 MERL fits) and records which materials it saw, so
that a held-out claim can be checked with ``gonio prior show``.
"""

from __future__ import annotations

import sys

from . import options
from .options import UsageError, print_json


def add_prior(sub):
    from ..reconstruction.measured import DATABASES
    from ..reconstruction.prior import DEFAULT_COMPONENTS

    p = sub.add_parser("prior", help="train or inspect a learned prior (for --method prior / pca)",
                       description="Train a learned prior (principal components of mapped log tables) from "
                                   "the shipped measured materials, or show what a prior file was trained on.")
    actions = p.add_subparsers(dest="prior_action", metavar="ACTION", required=True)
    t = actions.add_parser("train", help="train a prior from shipped materials",
                           description="Train a prior from the shipped materials of the databases given, minus "
                                       "the excluded ones, streaming one table at a time. Without -o, "
                                       "--default writes the default prior into the cache (the MERL fits "
                                       "without the six seed materials; what --prior default loads).")
    t.add_argument("--db", nargs="+", choices=DATABASES, default=["merl"], metavar="DB",
                   help=f"databases to train on ({', '.join(DATABASES)}; default merl)")
    t.add_argument("--exclude", nargs="+", default=[], metavar="NAME",
                   help="materials left out (DB/NAME, or NAME where unique), e.g. those you will score")
    t.add_argument("--tables", metavar="DIR", default=None,
                   help="read NAME.binary tables from DIR where present (else the shipped fit is evaluated)")
    t.add_argument("--components", type=options.positive_int, default=DEFAULT_COMPONENTS,
                   help=f"leading components kept (default {DEFAULT_COMPONENTS})")
    t.add_argument("--mapping", choices=("log", "nielsen"), default="log",
                   help="log: log(rho + eps), fast's domain (default); nielsen: Nielsen et al.'s "
                        "cosine-weighted log against the median table (the pca baseline's)")
    t.add_argument("-o", "--output", metavar="PRIOR.npz", default=None, help="where to write the prior")
    t.add_argument("--default", action="store_true",
                   help="train the default prior into the cache (takes no other option)")
    t.add_argument("--json", action="store_true", help="print what was trained as one JSON object")
    t.set_defaults(func=cmd_prior_train)
    s = actions.add_parser("show", help="what a prior holds and was trained on",
                           description="Print a prior's components, mapping and training materials.")
    s.add_argument("prior", metavar="PRIOR.npz", help="a prior file, or 'default' for the default prior")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_prior_show)


def _progress(stage, done, total):
    if sys.stderr.isatty():
        print(f"\r{stage}: {done}/{total}", end="\n" if done == total else "", file=sys.stderr, flush=True)


def cmd_prior_train(args):
    from ..reconstruction.prior_store import DEFAULT_EXCLUDED, default_prior_path, describe, train_from_databases

    if args.default:
        changed = [flag for flag, on in (("--db", args.db != ["merl"]), ("--exclude", bool(args.exclude)),
                                         ("--tables", args.tables is not None), ("-o", args.output is not None),
                                         ("--mapping", args.mapping != "log")) if on]
        if changed:
            raise UsageError(f"--default trains the default prior as it is defined; leave out {changed[0]}")
        output, databases, exclude = default_prior_path(), ("merl",), DEFAULT_EXCLUDED
    elif args.output is None:
        raise UsageError("give -o PRIOR.npz (or --default for the default prior in the cache)")
    else:
        options.check_output(args.output)
        output, databases, exclude = args.output, args.db, args.exclude
    prior = train_from_databases(databases, exclude, components=args.components, mapping=args.mapping,
                                 tables_dir=args.tables, progress=_progress)
    prior.save(output)
    summary = describe(prior) | {"path": str(output)}
    if args.json:
        print_json(summary)
        return
    print(f"wrote {output}: {prior.n_components} components ({prior.mapping} mapping) from "
          f"{len(prior.trained_on)} materials of {', '.join(databases)}"
          + (f", without {len(exclude)}" if exclude else ""))


def cmd_prior_show(args):
    from ..reconstruction.prior_store import default_prior_path, describe, load_prior

    if args.prior == "default" and not default_prior_path().is_file():
        raise UsageError(f"the default prior is not built yet ({default_prior_path()}); "
                         "run gonio prior train --default, or any command with --method prior")
    prior = load_prior(args.prior)
    summary = describe(prior)
    if args.json:
        print_json(summary)
        return
    print(f"{args.prior}: {summary['components']} components, {summary['mapping']} mapping, trained on "
          f"{summary['materials']} materials:")
    print("  " + ", ".join(summary["trained_on"]))
