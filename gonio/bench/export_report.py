"""The targets and the Markdown report of ``gonio bench export`` (:mod:`gonio.bench.export`).

Targets of issue 14 (each ``{"id", "target", "passed", "complete", "detail"}``;
``passed`` None when nothing is measured yet):

* (a) every seed's ``.bsdf`` rendered by Mitsuba 3 at Metric 1 >= :data:`TARGET_BSDF_DB`
  dB against gonio's render of the table;
* (b) the principled fit's Metric 1 against the table over every MERL
  material, median and worst (reported; "passed" means all were measured), and
  Mitsuba's render of the fitted parameters within :data:`TARGET_AGREEMENT_DB`
  of gonio's render of them, as Metric 1 against the table;
* (c) every MaterialX document validates, every glTF file loads with pygltflib
  (and every Mitsuba fragment loads);
* (d) a round trip within :data:`TARGET_ROUNDTRIP_DB` where the format is
  lossless for what it holds: the glTF parameters read back (exactly, so
  their table is the same table); the ``.bsdf`` format resamples the table,
  so its re-imported table's Metric 1 is reported beside Mitsuba's render of
  the same file.
"""

from __future__ import annotations

import math

from . import common
from .common import fmt, markdown_table, median

TARGET_BSDF_DB = 35.0
TARGET_AGREEMENT_DB = 1.0
TARGET_ROUNDTRIP_DB = 0.5
WORST = 10


def _finite(value):
    return isinstance(value, (int, float)) and math.isfinite(value)


def _target(ident, text, passed, complete, detail):
    return {"id": ident, "target": text, "passed": passed, "complete": complete, "detail": detail}


def targets(data) -> list[dict]:
    """The four targets' verdicts over what ``data`` holds so far."""
    config = data["config"]
    bsdf, fits = data.get("bsdf", []), data.get("fits", [])
    bsdf_done = len(bsdf) == len(config["bsdf_materials"])
    fits_done = len(fits) == len(config["fit_materials"])
    out = []

    if bsdf:
        worst = min(bsdf, key=lambda r: r["render_psnr"])
        passed = all(r["render_psnr"] >= TARGET_BSDF_DB for r in bsdf)
        detail = f"worst {worst['material']} {fmt(worst['render_psnr'])} dB over {len(bsdf)} materials"
    else:
        passed, detail = None, "no .bsdf row yet"
    out.append(_target("a", f"Mitsuba 3 renders every seed's .bsdf within Metric 1 >= {TARGET_BSDF_DB:g} dB of "
                            "gonio's render", passed, bsdf_done, detail))

    if fits:
        m1 = [r["render_psnr"] for r in fits]
        worst = min(fits, key=lambda r: r["render_psnr"])
        detail = (f"median {fmt(median(m1))} dB, worst {fmt(worst['render_psnr'])} dB ({worst['material']}) "
                  f"over {len(fits)} materials")
        passed = fits_done
    else:
        passed, detail = None, "no fit yet"
    out.append(_target("b", f"{config['model']} fit's Metric 1 against the table on every MERL material: median "
                            "and worst reported", passed, fits_done, detail))

    if fits:
        diffs = [r["difference_db"] for r in fits if _finite(r.get("difference_db"))]
        worst = max(fits, key=lambda r: abs(r.get("difference_db", math.inf)))
        within = sum(1 for d in diffs if abs(d) <= TARGET_AGREEMENT_DB)
        direct = [r["mitsuba_vs_direct_psnr"] for r in fits if _finite(r.get("mitsuba_vs_direct_psnr"))]
        grid = [r["table_difference_db"] for r in fits if _finite(r.get("table_difference_db"))]
        passed = within == len(fits)
        detail = (f"{within} of {len(fits)} within {TARGET_AGREEMENT_DB:g} dB; worst {worst['material']} "
                  f"{worst.get('difference_db', math.nan):+.2g} dB; Mitsuba's images against gonio's of the same "
                  f"parameters: worst {fmt(min(direct) if direct else None)} dB. Through the MERL grid (gonio "
                  f"rendering the model's table): {sum(abs(g) <= TARGET_AGREEMENT_DB for g in grid)} of "
                  f"{len(grid)} within {TARGET_AGREEMENT_DB:g} dB, worst "
                  f"{fmt(max(grid, key=abs) if grid else None, '+.2f')} dB")
    else:
        passed, detail = None, "no fit yet"
    out.append(_target("b'", f"Mitsuba's render of the fitted parameters within {TARGET_AGREEMENT_DB:g} dB of "
                             "gonio's render of them (Metric 1 against the table)", passed, fits_done, detail))

    if fits:
        keys = ("materialx_valid", "gltf_loads", "mitsuba_scene_loads")
        bad = [(r["material"], k) for r in fits for k in keys if not r.get(k)]
        passed = not bad
        detail = (f"{len(fits)} MaterialX documents, glTF files and Mitsuba fragments; "
                  + ("all load" if not bad else "failed: " + ", ".join(f"{m} {k}" for m, k in bad[:5])))
    else:
        passed, detail = None, "no fit yet"
    out.append(_target("c", "every MaterialX document validates, every glTF file loads with pygltflib",
                       passed, fits_done, detail))

    if bsdf or fits:
        gaps = [(r["material"], r["render_psnr"] - r["roundtrip_psnr"]) for r in bsdf
                if _finite(r.get("render_psnr")) and _finite(r.get("roundtrip_psnr"))]
        gltf_exact = bool(fits) and all(r.get("gltf_roundtrip_exact") for r in fits)
        worst = min(bsdf, key=lambda r: r["roundtrip_psnr"]) if bsdf else None
        widest = max(gaps, key=lambda g: abs(g[1])) if gaps else None
        # Judged where the format is lossless for what it holds (the glTF parameters); the .bsdf resamples the
        # table, so its round trip is a figure to read, with its gap to Mitsuba's render of the same file.
        passed = gltf_exact if fits else None
        detail = (("glTF parameters read back exactly" if gltf_exact else "glTF parameters did NOT read back")
                  + (f"; .bsdf (lossy) re-imported: worst {worst['material']} {fmt(worst['roundtrip_psnr'])} dB, "
                     f"widest gap to Mitsuba's render of the file {widest[0]} {widest[1]:+.2f} dB" if worst else ""))
    else:
        passed, detail = None, "nothing measured yet"
    out.append(_target("d", f"round trip within {TARGET_ROUNDTRIP_DB:g} dB where the format is lossless (glTF "
                            "parameters); the .bsdf's re-import reported", passed, bsdf_done and fits_done, detail))
    return out


def status(target) -> str:
    """PASS / FAIL / not measured, with "(partial)" when not every row is in."""
    word = common.verdict(target["passed"])
    return word if target["complete"] or target["passed"] is None else f"{word} (partial)"


def _params_cell(params):
    return (f"({', '.join(f'{c:.3f}' for c in params['base_color'])}) m {params['metallic']:.2f} "
            f"r {params['roughness']:.2f} s {params['specular']:.2f}"
            + (f" sh {params['sheen']:.2f} cc {params['clearcoat']:.2f}/{params['clearcoat_gloss']:.2f}"
               if params.get("model", "principled") == "principled" else ""))


def render_markdown(data) -> str:
    """The report of :func:`gonio.bench.export.run`'s data (partial data gives a partial report)."""
    config = data["config"]
    bsdf, fits = data.get("bsdf", []), data.get("fits", [])
    out = ["# Export: the table taken to the renderer (issue 14)", "",
           common.header_markdown(data["runs"][-1], data["runs"]), ""]
    if len(fits) < len(config["fit_materials"]) or len(bsdf) < len(config["bsdf_materials"]):
        out += [f"**Partial results**: {len(bsdf)} of {len(config['bsdf_materials'])} .bsdf rows and {len(fits)} "
                f"of {len(config['fit_materials'])} fits so far.", ""]
    out += ["## Targets", "", markdown_table(
        ["target", "verdict", "figure"],
        [[f"({t['id']}) {t['target']}", status(t), t["detail"]] for t in data.get("targets", targets(data))]), ""]

    out += ["## (a), (d) Mitsuba 3 `measured` plugin: the RGL `.bsdf` of each table", "",
            "Metric 1 of Mitsuba 3's (`scalar_rgb`) render of the exported file against gonio's render of the "
            "table, per light (L3 is the grazing back light); the re-imported table (our reader of the file) "
            "against the table; our reader's render against Mitsuba's.", ""]
    rows = [[r["material"], fmt(r["render_psnr"]),
             " / ".join(fmt(v) for v in r.get("render_psnr_per_light", [])),
             fmt(r["roundtrip_psnr"]), fmt(r.get("reader_vs_mitsuba_psnr")),
             f"{r['bytes'] / 1e6:.1f}", fmt(r["seconds"], ".1f")] for r in bsdf]
    out += [markdown_table(["material", "Mitsuba vs gonio (dB)", "L1 / L2 / L3", "re-imported (dB)",
                            "reader vs Mitsuba (dB)", "MB", "s"], rows), ""]

    if fits:
        m1 = sorted(fits, key=lambda r: r["render_psnr"])
        out += [f"## (b) The {config['model']} fit on every MERL material", "",
                f"Fitted in the log domain, cosine-weighted, on {config['cells']} valid cells per material; "
                "Metric 1 and Metric 3 of the model's table against the whole table. \"Mitsuba\" is Metric 1 "
                "of Mitsuba's principled render of the fitted parameters against the table; \"difference\" "
                "its gap to gonio's render of the same parameters at the pixels' exact directions, \"via "
                "table\" its gap to gonio's render of the model's MERL table (Metric 1 column; the table "
                "holds each cell's value at its lower corner, which the measured table shares, so the fit "
                "scores higher through it than at exact directions); \"agreement\" Metric 1 of Mitsuba's "
                "images against gonio's exact-direction images of the parameters.", "",
                markdown_table(["", "median", "worst", "best"], [
                    ["Metric 1 (dB)", fmt(median(r["render_psnr"] for r in fits)), fmt(m1[0]["render_psnr"]),
                     fmt(m1[-1]["render_psnr"])],
                    ["Metric 3", fmt(median(r["log_rmse"] for r in fits), ".4f"),
                     fmt(max(r["log_rmse"] for r in fits), ".4f"), fmt(min(r["log_rmse"] for r in fits), ".4f")],
                    ["Mitsuba minus gonio's render of the parameters (dB)",
                     fmt(median(r.get("difference_db", math.nan) for r in fits), "+.2g"),
                     fmt(max((r.get("difference_db", math.nan) for r in fits), key=abs), "+.2g"), ""],
                    ["Mitsuba minus gonio's render of the model table (dB)",
                     fmt(median(r.get("table_difference_db", math.nan) for r in fits), "+.2f"),
                     fmt(max((r.get("table_difference_db", math.nan) for r in fits), key=abs), "+.2f"), ""],
                    ["seconds per fit", fmt(median(r["seconds"] for r in fits), ".1f"),
                     fmt(max(r["seconds"] for r in fits), ".1f"), fmt(min(r["seconds"] for r in fits), ".1f")],
                ]), "",
                f"Under 30 dB (what this analytic model cannot represent): {sum(r['render_psnr'] < 30 for r in fits)} "
                f"of {len(fits)}; under 35 dB: {sum(r['render_psnr'] < 35 for r in fits)}.", "",
                f"### The {WORST} worst fits", "",
                markdown_table(["material", "Metric 1 (dB)", "Metric 3", "parameters"],
                               [[r["material"], fmt(r["render_psnr"]), fmt(r["log_rmse"], ".4f"),
                                 _params_cell(r["params"])] for r in m1[:WORST]]), "",
                "### Every fit", "",
                markdown_table(["material", "Metric 1 (dB)", "Metric 3", "Mitsuba (dB)", "difference (dB)",
                                "via table (dB)", "agreement (dB)", "MaterialX", "glTF", "Mitsuba XML", "s"],
                               [[r["material"], fmt(r["render_psnr"]), fmt(r["log_rmse"], ".4f"),
                                 fmt(r.get("mitsuba_vs_table_psnr")), fmt(r.get("difference_db"), "+.2g"),
                                 fmt(r.get("table_difference_db"), "+.2f"),
                                 fmt(r.get("mitsuba_vs_direct_psnr")), "valid" if r.get("materialx_valid") else "NO",
                                 "loads" if r.get("gltf_loads") else "NO",
                                 "loads" if r.get("mitsuba_scene_loads") else "NO", fmt(r["seconds"], ".1f")]
                                for r in sorted(fits, key=lambda r: r["material"])])]
    return "\n".join(out)
