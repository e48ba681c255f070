"""``gonio export``: a table as a file a renderer reads, with its provenance record beside it.

The table is a material by name, a MERL ``.binary`` file, or a run of a
sample store (``--db FILE --run ID``: the run's final table, with the run's
own record: white reference, rig, plan, reconstruction, corrections,
uncertainty).  The formats are :data:`gonio.export.FORMATS`; every export
writes ``OUT`` and ``OUT.provenance.json``::

    gonio export merl/dark-red-paint --format mitsuba -o dark-red-paint.bsdf
    gonio export gonio-demo/glossy-plastic.binary --format materialx -o plastic.mtlx
    gonio export --db gonio-demo/demo.sqlite --run 1 --format merl -o run-1.binary
"""

from __future__ import annotations

from pathlib import Path

from ..files import check_path
from . import options
from .options import JSON_NOTE, UsageError, check_output, print_json


def _format_help():
    from ..export import FORMATS

    return "; ".join(f"{name}: {spec.what} ({spec.suffix})" for name, spec in FORMATS.items())


def add_export(sub):
    from ..export import FORMATS, MODELS

    p = sub.add_parser("export", help="write a table for a renderer (Mitsuba 3, MaterialX, glTF, MERL) with its "
                                      "provenance record",
                       description="Write a table as a file a renderer reads, and OUT.provenance.json beside it: "
                                   "what the values are (BRDF in 1/sr, not x cos, not a reflectance factor), "
                                   "the white reference, the rig and its reach, the plan, the reconstruction, "
                                   "the corrections applied, the readings' uncertainty, gonio's version and "
                                   "commit. Formats: " + _format_help() + ".",
                       epilog="A table file with a sidecar beside it (as gonio demo and gonio acquire write) "
                              "keeps that record as the new record's source.upstream. " + JSON_NOTE)
    p.add_argument("table", metavar="TABLE|MATERIAL", nargs="?",
                   help="a MERL .binary table or a material by name (a built-in, or a shipped measured material "
                        "such as merl/dark-red-paint); or give --db and --run")
    p.add_argument("--db", type=Path, metavar="FILE", help="a sample store: export the final table of --run")
    p.add_argument("--run", type=options.positive_int, metavar="ID", help="with --db: the run to export")
    p.add_argument("--format", required=True, choices=tuple(FORMATS), help="the file format to write")
    p.add_argument("--model", choices=MODELS, default="principled",
                   help="the analytic model of materialx, gltf and mitsuba-scene (default principled)")
    p.add_argument("-o", "--output", metavar="OUT", required=True, help="the file to write")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: output, sidecar, format, bytes, sha256, fit (fitted formats)")
    p.set_defaults(func=cmd_export)


def _run_table(args):
    """``(table, record)`` of ``--db FILE --run ID``: the run's final table and the run's record."""
    from ..acquisition.store import Store
    from ..export.provenance import final_table_path, run_record
    from ..reconstruction.merl import read_merl

    check_path(args.db, lambda problem: UsageError(f"store {args.db}: {problem}"))
    with Store(args.db, read_only=True) as store:
        path = final_table_path(store, args.run)
        table = read_merl(path)
        record = run_record(store, args.run, table=table, estimate={"final": True}, store_path=args.db)
    record["source"]["table_file"] = str(path)
    return table, record


def _named_table(args):
    from ..export.provenance import table_record
    from ..reconstruction.materials import check_material

    table = check_material(args.table, "table")
    return table, table_record(args.table, table=table)


def cmd_export(args):
    from ..export import export_table
    from ..export.provenance import sidecar_path

    if (args.table is None) == (args.db is None):
        raise UsageError("give a table (a .binary file or a material name) or --db FILE --run ID, not both")
    if (args.db is None) != (args.run is None):
        raise UsageError("--db and --run go together: --db FILE --run ID exports that run's final table")
    check_output(args.output)
    table, record = _run_table(args) if args.db is not None else _named_table(args)
    record = export_table(table, args.format, args.output, record, model=args.model)
    sidecar = sidecar_path(args.output)
    if args.json:
        out = record["output"]
        print_json({"output": str(args.output), "sidecar": str(sidecar), "format": args.format,
                    "bytes": out["bytes"], "sha256": out["sha256"], "fit": record.get("fit")})
        return
    fit = record.get("fit")
    if fit is not None:
        psnr = fit.get("render_psnr_against_table")
        print(f"fitted {fit['model']}: render PSNR against the table "
              + ("–" if psnr is None else f"{psnr:.2f} dB") + f" ({fit['seconds']:.1f} s)")
    print(f"wrote {args.output}")
    print(f"wrote {sidecar}")
