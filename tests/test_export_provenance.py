"""The provenance record and the export registry: a real demo run's sidecar checked against its store, the
records of named tables and files, ``gonio export`` end to end, and every bad input a clear error.

The demo is the real one (a simulator process over a socket, a SQLite store, the online reconstruction) at
0.2 %, with a drifting lamp so the drift correction has something to record; everything else reads its
store and files.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.cli import main
from gonio.export import FORMATS, ExportError, export_table, get_format
from gonio.export.provenance import (
    FORMAT,
    ProvenanceError,
    file_digest,
    final_table_path,
    read_sidecar,
    run_record,
    sidecar_path,
    table_record,
    table_summary,
    write_sidecar,
)
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import read_merl, write_merl
from gonio.reconstruction.metrics import evaluate

from cli_support import assert_one_line_error, run_gonio, strict_json


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """``gonio demo`` at 0.2 % with lamp drift: its folder and its --json record."""
    out = tmp_path_factory.mktemp("demo")
    result = run_gonio("demo", "--rate", "0.002", "--drift", "0.3", "--method", "fast", "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr
    return out, strict_json(result.stdout)


def test_the_demo_writes_the_runs_record_beside_its_table(demo):
    out, result = demo
    table_file = out / "glossy-plastic.binary"
    assert result["provenance"] == str(sidecar_path(table_file))
    record = read_sidecar(sidecar_path(table_file))
    assert record["format"] == FORMAT and record["version"] == 1
    assert record["quantity"]["unit"] == "1/sr" and record["quantity"]["name"] == "BRDF"
    assert record["quantity"]["times_cos_theta_i"] is False and record["quantity"]["reflectance_factor"] is False
    assert record["channels"]["names"] == ["red", "green", "blue"]
    assert record["software"]["version"] and "commit" in record["software"]
    # the sidecar belongs to exactly this file
    assert record["output"]["sha256"] == file_digest(table_file)
    assert record["output"]["bytes"] == table_file.stat().st_size
    table = read_merl(table_file)
    assert record["table"]["valid_cells"] == int(geometric_valid_mask().sum())
    assert record["table"]["max"] == pytest.approx(table[geometric_valid_mask()].max(axis=0).tolist())

    with Store(out / "demo.sqlite", read_only=True) as store:
        run = store.get_run(result["run"])
        calibrations = store.calibrations(result["run"])
        arrays = store.reading_arrays(result["run"])
        plan = store.get_plan(run["plan_id"])
    source = record["source"]
    assert source["kind"] == "run" and source["run"] == result["run"] and source["state"] == "completed"
    assert source["readings"] == result["readings"] == arrays["cells"].size
    assert source["reference"] == "glossy-plastic" and source["identity"]["model"] == "gonio-sim"
    assert record["white_reference"]["references"] == len(calibrations) >= 2
    assert record["white_reference"]["lamp"]["total"] > 0  # the lamp drifted, the record says by how much
    assert record["plan"]["rate"] == 0.002 and record["plan"]["entries"] == len(plan["entries"])
    assert record["rig"]["file"] == plan["rig"]
    reach = record["rig"]["reach"]
    assert reach["reachable"] + reach["unreachable"] == reach["valid"] == record["table"]["valid_cells"]
    recon = record["reconstruction"]
    assert recon["final"] is True and recon["method"] == result["method"] == "fast" and recon["prior"] is None
    assert recon["metrics_against_reference"]["render_psnr"] == pytest.approx(result["render_psnr"])
    assert recon["held_out_estimate"]["log_rmse"] is not None
    corrections = {c["name"]: c for c in record["corrections"]}
    assert corrections["lamp_drift"]["applied"] and corrections["lamp_drift"]["references"] == len(calibrations)
    assert corrections["dark"]["applied"] and corrections["cos_theta_i"]["applied"]
    assert corrections["exposure"]["policy"]["exposure"] == "auto"
    assert corrections["not_corrected"]["applied"] is False
    sigma = record["uncertainty"]
    assert sigma["readings_with_sigma"] == arrays["cells"].size  # the simulator's readings all carry sigma
    relative = arrays["sigma"] / arrays["reflectance"]
    assert sigma["relative_median"] == pytest.approx(np.median(relative, axis=0).tolist())
    coverage = record["coverage"]
    assert coverage["measured_cells"] == np.unique(arrays["cells"]).size
    assert 0 < coverage["measured_share"] < 0.01


def test_run_record_of_a_run_with_nothing_measured(tmp_path):
    plan = make_plan(0.0005, seed=3).to_dict()
    plan["entries"] = plan["entries"][:10]
    with Store(tmp_path / "empty.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan), "socket://127.0.0.1:9")
        record = run_record(store, run_id)
        assert record["source"]["readings"] == 0 and record["source"]["state"] == "created"
        assert record["white_reference"]["references"] == 0 and "no lamp reference" in record["white_reference"]["note"]
        assert record["reconstruction"] is None and record["uncertainty"] is None and "table" not in record
        assert record["coverage"]["measured_cells"] == 0
        applied = {c["name"]: c["applied"] for c in record["corrections"]}
        assert not applied["dark"] and not applied["lamp_drift"]
        with pytest.raises(ProvenanceError, match=f"run {run_id} \\(created\\) has no final table file"):
            final_table_path(store, run_id)
        with pytest.raises(Exception, match="no run with id 99"):
            run_record(store, 99)
    json.dumps(record, allow_nan=False)  # strict JSON


def test_records_of_named_tables():
    builtin = table_record("glossy-plastic")
    assert builtin["source"]["kind"] == "builtin" and "clear coat" in builtin["source"]["model"]
    assert builtin["reconstruction"] is None
    shipped = table_record("merl/dark-red-paint")
    assert shipped["source"] == {**shipped["source"], "kind": "shipped", "name": "merl/dark-red-paint",
                                 "database": "merl"}
    assert "neural fit" in shipped["source"]["what"]
    with pytest.raises(ProvenanceError, match="no such file"):
        table_record("not-a-material.binary")


def test_a_file_keeps_its_sidecar_as_upstream_and_notices_a_changed_file(tmp_path):
    table = builtin_table("fabric")
    path = tmp_path / "fabric.binary"
    first = export_table(table, "merl", path, table_record("fabric", table=table))
    again = table_record(path, table=table)
    assert again["source"]["kind"] == "file" and again["source"]["upstream"]["source"]["name"] == "fabric"
    assert again["source"]["upstream_matches"] is True
    assert again["source"]["sha256"] == first["output"]["sha256"]
    changed = table.copy()
    changed[10, 10, 10] *= 2
    write_merl(path, changed)
    stale = table_record(path)
    assert stale["source"]["upstream_matches"] is False and "changed after gonio wrote it" in stale["source"]["note"]
    sidecar_path(path).write_text("{broken")
    assert "cannot be read" in table_record(path)["source"]["note"]
    bare = tmp_path / "bare.binary"
    write_merl(bare, table)
    assert "did not describe" in table_record(bare)["source"]["note"]


def test_sidecars_refuse_what_is_not_a_record(tmp_path):
    target = tmp_path / "x.binary"
    with pytest.raises(ProvenanceError, match="not a gonio-provenance record"):
        write_sidecar(target, {"format": "something else"})
    with pytest.raises(ProvenanceError, match="not JSON-able"):
        write_sidecar(target, {"format": FORMAT, "version": 1, "bad": object()})
    good = write_sidecar(target, table_record("rough-metal"))
    assert read_sidecar(good)["source"]["name"] == "rough-metal"
    text = good.read_text()
    good.write_text(text[: len(text) // 2])  # truncated
    with pytest.raises(ProvenanceError, match="is not JSON"):
        read_sidecar(good)
    good.write_text(json.dumps({"format": FORMAT, "version": 99}))
    with pytest.raises(ProvenanceError, match="version 99"):
        read_sidecar(good)
    good.write_text("[1, 2]")
    with pytest.raises(ProvenanceError, match="not a gonio-provenance record"):
        read_sidecar(good)
    with pytest.raises(ProvenanceError, match="no such file"):
        read_sidecar(tmp_path / "missing.provenance.json")
    with pytest.raises(ProvenanceError, match="shape"):
        table_summary(np.zeros((90, 90, 180)))


def test_the_registry_names_every_format_and_refuses_others(tmp_path):
    assert list(FORMATS) == ["merl", "mitsuba", "materialx", "gltf", "mitsuba-scene"]
    assert {f.suffix for f in FORMATS.values()} == {".binary", ".bsdf", ".mtlx", ".gltf", ".xml"}
    with pytest.raises(ExportError, match="unknown export format 'obj': give one of merl, mitsuba"):
        get_format("obj")
    with pytest.raises(ExportError, match="unknown analytic model 'phong'"):
        export_table(builtin_table("fabric"), "gltf", tmp_path / "x.gltf", table_record("fabric"), model="phong")
    assert not (tmp_path / "x.gltf").exists()


def test_gonio_export_merl_is_lossless_with_its_record(tmp_path):
    out = tmp_path / "plastic.binary"
    assert main(["export", "glossy-plastic", "--format", "merl", "-o", str(out)]) == 0
    table = builtin_table("glossy-plastic")
    back = read_merl(out)
    assert evaluate(table, back)["render_psnr"] > 300  # the round trip (d): lossless (a few ulps of scaling)
    np.testing.assert_allclose(back, table, rtol=1e-14)
    record = read_sidecar(sidecar_path(out))
    assert record["output"] == {**record["output"], "format": "merl", "record_embedded": False, "lossless": True,
                                "sha256": file_digest(out)}
    assert record["source"]["kind"] == "builtin"


def test_gonio_export_of_a_run_and_of_the_demos_table(demo, tmp_path):
    out, result = demo
    by_run = tmp_path / "run.binary"
    done = run_gonio("export", "--db", str(out / "demo.sqlite"), "--run", str(result["run"]), "--format", "merl",
                     "-o", str(by_run), "--json")
    assert done.returncode == 0, done.stderr
    printed = strict_json(done.stdout)
    assert printed["sha256"] == file_digest(by_run) == file_digest(out / "glossy-plastic.binary")
    record = read_sidecar(printed["sidecar"])
    assert record["source"]["kind"] == "run" and record["source"]["table_file"] == result["table"]
    # a table file with gonio's sidecar: the run's record comes along as upstream
    by_file = tmp_path / "file.binary"
    assert main(["export", result["table"], "--format", "merl", "-o", str(by_file)]) == 0
    upstream = read_sidecar(sidecar_path(by_file))["source"]["upstream"]
    assert upstream["source"]["run"] == result["run"] and upstream["white_reference"]["references"] >= 2
    assert read_sidecar(sidecar_path(by_file))["corrections"] == upstream["corrections"]


def _in_process(capsys, *argv):
    """``gonio ARGV`` run in this process, as a CompletedProcess-like result for assert_one_line_error."""
    status = main(list(argv))
    captured = capsys.readouterr()
    return SimpleNamespace(returncode=status, stdout=captured.out, stderr=captured.err)


def test_gonio_export_errors_are_one_line(tmp_path, demo, capsys):
    out, result = demo
    cases = [
        (("export", "glossy-plastic", "--format", "obj", "-o", str(tmp_path / "x")), ("--format", "invalid choice")),
        (("export", "unobtainium", "--format", "merl", "-o", str(tmp_path / "x")), ("unknown table",)),
        (("export", "glossy-plastic", "--format", "merl", "-o", str(tmp_path / "no" / "x")), ("does not exist",)),
        (("export", "--format", "merl", "-o", str(tmp_path / "x")), ("give a table",)),
        (("export", "--db", str(out / "demo.sqlite"), "--format", "merl", "-o", str(tmp_path / "x")),
         ("--db and --run go together",)),
        (("export", "--db", str(tmp_path / "none.sqlite"), "--run", "1", "--format", "merl", "-o",
          str(tmp_path / "x")), ("cannot be read (no such file)",)),
        (("export", "--db", str(out / "demo.sqlite"), "--run", "5", "--format", "merl", "-o", str(tmp_path / "x")),
         ("no run with id 5",)),
    ]
    for argv, words in cases:
        assert_one_line_error(_in_process(capsys, *argv), *words)
    truncated = tmp_path / "short.binary"
    truncated.write_bytes((out / "glossy-plastic.binary").read_bytes()[:1000])
    assert_one_line_error(_in_process(capsys, "export", str(truncated), "--format", "merl", "-o",
                                      str(tmp_path / "y")), "short.binary")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_gonio_export_mitsuba_carries_the_record_and_mitsuba_renders_it(demo, tmp_path):
    from gonio.export.mitsuba_bsdf import read_bsdf_description
    from gonio.export.mitsuba_render import mitsuba_render_psnr

    out, result = demo
    bsdf = tmp_path / "plastic.bsdf"
    assert main(["export", result["table"], "--format", "mitsuba", "-o", str(bsdf)]) == 0
    sidecar = read_sidecar(sidecar_path(bsdf))
    inside = read_bsdf_description(bsdf)["metadata"]
    assert inside == {key: value for key, value in sidecar.items() if key != "output"}
    assert inside["quantity"]["unit"] == "1/sr" and inside["source"]["upstream"]["source"]["run"] == result["run"]
    assert sidecar["output"] == {**sidecar["output"], "format": "mitsuba", "record_embedded": True,
                                 "lossless": False, "sha256": file_digest(bsdf)}
    # Mitsuba 3 loads the file and renders the protocol's sphere close to gonio's render of the table
    psnr = mitsuba_render_psnr(read_merl(result["table"]), {"type": "measured", "filename": str(bsdf)})
    assert psnr >= 35


@pytest.fixture(scope="module")
def plastic_fit():
    """A small principled fit of the glossy plastic (2,000 cells: a few seconds), shared by the fitted formats."""
    from gonio.export.analytic import fit_table

    return fit_table(builtin_table("glossy-plastic"), "principled", cells=2000, max_evaluations=40)


def _without_output(record):
    return {key: value for key, value in record.items() if key != "output"}


def _without_nulls(value):
    if isinstance(value, dict):
        return {key: _without_nulls(item) for key, item in value.items() if item is not None}
    if isinstance(value, list):
        return [_without_nulls(item) for item in value]
    return value


def test_the_fitted_formats_carry_the_record_and_their_consumers_take_them(tmp_path, plastic_fit):

    import MaterialX as mx
    import mitsuba as mi
    import pygltflib

    from gonio.export.materialx_doc import validate_materialx

    mi.set_variant("scalar_rgb")
    table = builtin_table("glossy-plastic")
    record = table_record("glossy-plastic", table=table)
    written = {}
    for name in ("materialx", "gltf", "mitsuba-scene"):
        path = tmp_path / f"plastic{FORMATS[name].suffix}"
        written[name] = (path, export_table(table, name, path, record, fit=plastic_fit))
        sidecar = read_sidecar(sidecar_path(path))
        assert sidecar == json.loads(json.dumps(written[name][1]))  # what export_table returned is the sidecar
        assert sidecar["fit"]["params"] == json.loads(json.dumps(plastic_fit.params.to_dict()))
        assert sidecar["fit"]["render_psnr_against_table"] == pytest.approx(plastic_fit.render_psnr)
        assert sidecar["output"]["record_embedded"] and sidecar["output"]["sha256"] == file_digest(path)
    # MaterialX: the library validates it; the record is the root's gonio_provenance attribute
    path, sidecar = written["materialx"]
    text = path.read_text()
    validate_materialx(text)
    doc = mx.createDocument()
    mx.readFromXmlString(doc, text)
    assert json.loads(doc.getAttribute("gonio_provenance")) == json.loads(json.dumps(_without_output(sidecar)))
    # glTF: pygltflib loads it; the record is in the material's extras
    path, sidecar = written["gltf"]
    gltf = pygltflib.GLTF2().load(str(path))
    assert len(gltf.materials) == 1
    # (pygltflib leaves out null values when it writes, so the glTF copy lacks the record's nulls)
    assert gltf.materials[0].extras["gonio"]["provenance"] == _without_nulls(_without_output(sidecar))
    # Mitsuba scene: Mitsuba 3 loads the fragment; the record is the JSON of its comment
    path, sidecar = written["mitsuba-scene"]
    text = path.read_text()
    assert mi.load_string(text) is not None
    comment = text.split("gonio provenance (JSON):\n", 1)[1].split("\n-->", 1)[0]
    assert json.loads(comment)["quantity"] == sidecar["quantity"]


def test_gonio_export_fits_a_model_for_the_fitted_formats(tmp_path, capsys):
    out = tmp_path / "metal.gltf"
    assert main(["export", "rough-metal", "--format", "gltf", "--model", "ggx", "-o", str(out), "--json"]) == 0
    printed = strict_json(capsys.readouterr().out)
    assert printed["fit"]["model"] == "ggx" and printed["fit"]["params"]["model"] == "ggx"
    assert printed["fit"]["render_psnr_against_table"] > 25  # rough-metal is a GGX conductor: the model fits it
    assert printed["sha256"] == file_digest(out) and printed["sidecar"] == str(sidecar_path(out))
    assert read_sidecar(sidecar_path(out))["fit"] == printed["fit"]


def test_export_needs_no_mitsuba(tmp_path):
    """The .bsdf writer is our numpy code: with mitsuba not importable, gonio export --format mitsuba still works."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['mitsuba'] = None\n"  # import mitsuba now raises ImportError
            "from gonio.cli import main\n"
            f"sys.exit(main(['export', 'fabric', '--format', 'mitsuba', '-o', {str(tmp_path / 'f.bsdf')!r}]))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert read_sidecar(sidecar_path(tmp_path / "f.bsdf"))["output"]["format"] == "mitsuba"
