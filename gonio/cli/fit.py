"""``gonio fit``: analytic parameters (principled or glTF's GGX) fitted to a table, optionally written out.

The fit is :func:`gonio.export.analytic.fit_table`; ``--format`` writes the
parameters as ``gonio export`` does (:func:`gonio.export.export_table`: the
file with the provenance record and the fit inside, and its sidecar)::

    gonio fit merl/dark-red-paint --model principled
    gonio fit paint.binary --model ggx --format gltf -o paint.gltf --json
"""

from __future__ import annotations

from pathlib import Path

from . import options
from .options import UsageError, check_output, print_json
from .tables import named

#: ``--format`` choices: the fitted formats of :data:`gonio.export.FORMATS`.
FORMATS = ("materialx", "gltf", "mitsuba-scene")


def add_fit(sub):
    from ..export.analytic import DEFAULT_CELLS, MODELS

    p = sub.add_parser(
        "fit", help="fit analytic material parameters (principled or ggx) to a table",
        description="Fit an analytic BRDF to a MERL table in the log domain, cosine-weighted (the loss of "
                    "Metric 3, on a random subsample of the valid cells), and report the fitted model's "
                    "Metric 1 and Metric 3 against the table. principled is Mitsuba 3's principled BSDF "
                    "(base_color, metallic, roughness, specular, sheen, clearcoat, clearcoat_gloss); ggx is "
                    "glTF 2.0's metallic-roughness BRDF (base_color, metallic, roughness, specular). An "
                    "analytic model cannot represent every material: Metric 1 says how far this one is.",
        epilog="--format writes the parameters: materialx (a standard_surface document, validated by the "
               "MaterialX library), gltf (a glTF 2.0 file with one material) or mitsuba-scene (a Mitsuba 3 "
               "<bsdf type=\"principled\"> fragment), each with the provenance record inside and in "
               "OUT.provenance.json, as gonio export writes them. --json prints one JSON object {model, params, "
               "render_psnr, log_rmse, seconds, cells[, output, sidecar]}.")
    p.add_argument("table", metavar="TABLE.binary", help="MERL .binary table, or a material by name " + named())
    p.add_argument("--model", choices=MODELS, default="principled", help="the analytic model (default principled)")
    p.add_argument("--cells", type=options.positive_int, default=DEFAULT_CELLS, metavar="N",
                   help=f"valid cells the fit looks at (default {DEFAULT_CELLS})")
    p.add_argument("--seed", type=options.non_negative_int, default=0, help="seed of the subsample (default 0)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="write the parameters in this format, with OUT.provenance.json beside it")
    p.add_argument("-o", "--output", metavar="OUT", default=None, help="file to write (with --format)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_fit)


def cmd_fit(args):
    from ..export.analytic import fit_table
    from ..reconstruction.materials import check_material

    if (args.format is None) != (args.output is None):
        raise UsageError("--format and -o/--output go together: give both to write the parameters, or neither")
    check_output(args.output)
    table = check_material(args.table, "table")
    fit = fit_table(table, model=args.model, cells=args.cells, seed=args.seed)
    result = fit.to_dict()
    if args.format:
        from ..export import export_table
        from ..export.provenance import sidecar_path, table_record

        export_table(table, args.format, Path(args.output), table_record(args.table, table=table),
                     model=args.model, fit=fit)
        result["output"] = str(args.output)
        result["sidecar"] = str(sidecar_path(args.output))
    if args.json:
        print_json(result)
        return
    p = fit.params
    print(f"model {p.model}: base_color {', '.join(f'{c:.4f}' for c in p.base_color)}, metallic {p.metallic:.4f}, "
          f"roughness {p.roughness:.4f}, specular {p.specular:.4f} (eta {p.eta:.4f})"
          + (f", sheen {p.sheen:.4f}, clearcoat {p.clearcoat:.4f}, clearcoat_gloss {p.clearcoat_gloss:.4f}"
             if p.model == "principled" else ""))
    print(f"render PSNR (metric 1)  {fit.render_psnr:.2f} dB of the model against the table")
    print(f"log RMSE (metric 3)     {fit.log_rmse:.4f}")
    print(f"fit                     {fit.seconds:.1f} s on {fit.cells} cells")
    if args.format:
        print(f"wrote {args.output}")
