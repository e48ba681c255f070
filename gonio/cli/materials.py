"""``gonio materials``: the materials a command can name (:func:`gonio.reconstruction.measured.describe`).

Lists the shipped measured materials (the neural fits of the MERL, RGL-EPFL
and Nielsen databases) by database, and the built-in analytic ones; any of
them can be given wherever a command takes a material, reference or table
(``merl/dark-red-paint``, or the bare name where only one database has
it)::

    gonio materials --db rgl
    gonio materials --json
"""

from __future__ import annotations

from . import options
from .options import print_json

#: Where the fits come from, printed under a listing.
ATTRIBUTION = ("Neural fits of measured data by Sztrajman, Rainer, Ritschel and Weyrich, \"Neural BRDF "
               "Representation and Importance Sampling\", CGF 40(6), 2021 (MIT licence); smoother than the "
               "measurements they were fitted to.")


def add_materials(sub):
    from ..reconstruction.measured import DATABASES

    p = sub.add_parser("materials", help="list the measured materials that ship with gonio",
                       description="List the shipped measured materials (neural fits of the MERL, RGL-EPFL and "
                                   "Nielsen databases) and the built-in analytic ones. Give one wherever a "
                                   "command takes a material or a table: DB/NAME (merl/dark-red-paint), or the "
                                   "bare NAME where only one database has it. A shipped material's table is "
                                   "computed on first use into the cache ($GONIO_CACHE_DIR, else "
                                   "~/.cache/gonio, under tables/DB/NAME.binary).")
    p.add_argument("--db", choices=DATABASES, default=None, help="only this database (default: all three)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object {materials: [{db, name, qualified, unique, source, cached}], "
                        "count, builtin}")
    p.set_defaults(func=cmd_materials)


def _columns(words, width=100):
    """``words`` in left-aligned columns no wider than ``width`` characters in all."""
    size = max(len(word) for word in words) + 2
    per_line = max(1, width // size)
    return ["  " + "".join(word.ljust(size) for word in words[i:i + per_line]).rstrip()
            for i in range(0, len(words), per_line)]


def cmd_materials(args):
    from ..reconstruction.measured import DATABASES, SOURCES, describe

    records = describe(args.db)
    builtin = options.builtin_names()
    if args.json:
        print_json({"materials": records, "count": len(records), "builtin": builtin})
        return
    lines = [] if args.db else [f"built-in ({len(builtin)}): {', '.join(builtin)}", ""]
    for db in DATABASES if args.db is None else (args.db,):
        listed = [r["name"] if r["unique"] else r["qualified"] for r in records if r["db"] == db]
        lines += [f"{db} ({len(listed)}, {SOURCES[db]}): give {db}/NAME, or NAME alone"] + _columns(listed) + [""]
    lines.append(ATTRIBUTION)
    print("\n".join(lines))
