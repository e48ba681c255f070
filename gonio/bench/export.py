"""``gonio bench export``: issue 14's targets, the renderer exports measured on real consumers.

Two parts, each rewritten into ``export.json`` / ``export.md`` after every
material (``resume=True`` keeps what is recorded):

* ``.bsdf`` rows (targets (a), (d)) for the seed materials: H1's
  :func:`gonio.export.mitsuba_bsdf.bsdf_check` writes the RGL tensor file,
  renders it with Mitsuba 3's ``measured`` plugin, reads it back with our
  reader, and scores both against gonio's render of the table.
* fit rows (targets (b), (c)) for every MERL material: the principled fit
  (:func:`gonio.export.analytic.fit_table`) and its Metric 1 against the
  table; Mitsuba's render of the fitted parameters against gonio's render
  of the same parameters (:func:`gonio.export.mitsuba_scene.render_check`);
  the MaterialX document validated by the library, the glTF file loaded by
  pygltflib and read back, the Mitsuba fragment loaded by ``mi.load_string``.

Tables are computed from the shipped fits in memory
(:func:`gonio.reconstruction.measured.evaluate`): nothing is written to the
cache, and the files the bench writes go to a temporary folder unless
``keep`` names one.  The targets and the report are
:mod:`gonio.bench.export_report`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from ..reconstruction import measured
from . import common
from . import export_report as report

NAME = "export"


def _fit_row(name, table, model, cells, workdir) -> dict:
    """Fit, render check and the three formats of one material."""
    from ..export.analytic import fit_table
    from ..export.mitsuba_scene import render_check

    fit = fit_table(table, model=model, cells=cells)
    row = {"material": name, **fit.to_dict()}
    start = time.perf_counter()
    row.update(render_check(fit.params, table))
    row["render_check_seconds"] = time.perf_counter() - start
    row.update(format_checks(fit.params, Path(workdir) / name))
    return row


def format_checks(params, stem) -> dict:
    """Target (c) for one parameter set: write MaterialX, glTF and Mitsuba files and load each with its consumer.

    Returns ``materialx_valid``, ``gltf_loads``, ``gltf_roundtrip_exact`` (the
    parameters read back from the glTF standard fields equal the written
    ones to 1e-9), ``mitsuba_scene_loads``, and ``*_error`` messages for
    what failed.
    """
    from ..export.gltf_material import read_gltf, write_gltf
    from ..export.materialx_doc import validate_materialx, write_materialx
    from ..export.mitsuba_render import load_mitsuba
    from ..export.mitsuba_scene import write_mitsuba_scene

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = {}
    mtlx, gltf, xml = stem.with_suffix(".mtlx"), stem.with_suffix(".gltf"), stem.with_suffix(".xml")
    record = {"bench": "gonio bench export"}
    try:
        write_materialx(params, mtlx, record)
        validate_materialx(mtlx.read_text(encoding="utf-8"))
        out["materialx_valid"] = True
    except Exception as error:  # the bench records any failure as a row, not a crash
        out.update(materialx_valid=False, materialx_error=str(error))
    try:
        import pygltflib

        write_gltf(params, gltf, record)
        loaded = pygltflib.GLTF2().load(str(gltf))
        out["gltf_loads"] = loaded is not None and len(loaded.materials) == 1
        back = read_gltf(gltf, model=params.model)
        fields = ("metallic", "roughness", "specular")
        out["gltf_roundtrip_exact"] = bool(
            all(abs(a - b) < 1e-9 for a, b in zip(back.base_color, params.base_color))
            and all(abs(getattr(back, f) - getattr(params, f)) < 1e-9 for f in fields))
    except Exception as error:
        out.update(gltf_loads=False, gltf_roundtrip_exact=False, gltf_error=str(error))
    try:
        mi = load_mitsuba()
        write_mitsuba_scene(params, xml, record)
        out["mitsuba_scene_loads"] = isinstance(mi.load_string(xml.read_text(encoding="utf-8")), mi.BSDF)
    except Exception as error:
        out.update(mitsuba_scene_loads=False, mitsuba_scene_error=str(error))
    return out


def _refresh_render_checks(data, table_of, save) -> None:
    """Recorded fit rows from before the direct render check get it from their stored parameters (no refit)."""
    from ..export.analytic import MaterialParams
    from ..export.mitsuba_scene import render_check

    for row in data["fits"]:
        if "mitsuba_vs_direct_psnr" in row:
            continue
        start = time.perf_counter()
        row.update(render_check(MaterialParams.from_dict(row["params"]), table_of(row["material"])))
        row["render_check_seconds"] = time.perf_counter() - start
        save()
        common.log(f"{row['material']}: render check refreshed, Mitsuba minus gonio {row['difference_db']:+.2f} dB")


def run(*, fit_materials=None, bsdf_materials=common.SEED_MATERIALS, model="principled", cells=None,
        out=common.DEFAULT_OUT, command="gonio bench export", resume=False, keep=None, table_of=None,
        remeasure_bsdf=False) -> dict:
    """Measure the export targets and write the report.

    Parameters
    ----------
    fit_materials : sequence of str, optional
        MERL materials to fit (default all 100).
    bsdf_materials : sequence of str
        MERL materials whose ``.bsdf`` export is checked (default the six seeds).
    model : {"principled", "ggx"}
        The fitted model (target (b) is about principled).
    cells : int, optional
        Cells per fit (default :data:`gonio.export.analytic.DEFAULT_CELLS`).
    out, command, resume
        As for the other benches.
    keep : path, optional
        Folder to keep the written files in (default a temporary folder, removed).
    table_of : callable, optional
        ``table_of(name) -> table``; default the shipped MERL fit evaluated in memory.
    remeasure_bsdf : bool
        With ``resume``: measure the ``.bsdf`` rows again (after a change of the writer) and keep the fits.
    """
    from ..export.analytic import DEFAULT_CELLS, MODELS
    from ..export.mitsuba_bsdf import bsdf_check

    if model not in MODELS:
        raise common.BenchError(f"model {model!r} is unknown; choose from {', '.join(MODELS)}")
    every = common.list_materials("merl")
    fit_materials = list(every if fit_materials is None else fit_materials)
    bsdf_materials = list(bsdf_materials)
    for name in fit_materials + bsdf_materials:
        if name not in every:
            raise common.BenchError(f"{name!r} is not a MERL material; gonio materials --db merl lists them")
    cells = DEFAULT_CELLS if cells is None else int(cells)
    table_of = table_of or (lambda name: measured.evaluate("merl", name))

    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, model=model, cells=cells)
    config = {"fit_materials": fit_materials, "bsdf_materials": bsdf_materials, "model": model, "cells": cells}
    data = {"bench": NAME, "runs": [header], "config": config, "bsdf": [], "fits": []}
    if resume and (old := files.load()) is not None:
        same = old.get("config", {}).get("model") == model and old.get("config", {}).get("cells") == cells
        if same:
            data["runs"] = list(old.get("runs", [])) + [header]
            data["bsdf"] = [] if remeasure_bsdf else [r for r in old.get("bsdf", [])
                                                      if r.get("material") in bsdf_materials]
            data["fits"] = [common.restore_trial(r) for r in old.get("fits", []) if r.get("material") in fit_materials]

    def save():
        data["targets"] = report.targets(data)
        files.write(data, report.render_markdown(data))

    save()
    with tempfile.TemporaryDirectory(prefix="gonio-bench-export-") as scratch:
        workdir = Path(keep) if keep is not None else Path(scratch)
        done = {r["material"] for r in data["bsdf"]}
        for name in [n for n in bsdf_materials if n not in done]:
            row = bsdf_check(table_of(name), workdir / "bsdf", name=name,
                             metadata={"source": f"merl/{name}", "bench": command})
            row["file"] = Path(row["file"]).name
            data["bsdf"].append({"material": name, **row})
            save()
            common.log(f"{name}.bsdf: Mitsuba vs gonio {common.fmt(row['render_psnr'])} dB, re-imported "
                       f"{common.fmt(row['roundtrip_psnr'])} dB, {row['seconds']:.1f} s")
        _refresh_render_checks(data, table_of, save)
        done = {r["material"] for r in data["fits"]}
        todo = [n for n in fit_materials if n not in done]
        with common.progress_bar(total=len(todo), desc="fits", unit="material") as bar:
            for name in todo:
                row = _fit_row(name, table_of(name), model, cells, workdir / "fits")
                data["fits"].append(row)
                save()
                common.log(f"{name}: {model} Metric 1 {common.fmt(row['render_psnr'])} dB, Mitsuba "
                           f"{common.fmt(row['mitsuba_vs_table_psnr'])} dB ({row['difference_db']:+.2f}), "
                           f"{row['seconds']:.1f} s")
                bar.update()
    return data
