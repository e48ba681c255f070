"""The analytic models, their fit, and the MaterialX / glTF / Mitsuba writers (issue 14, targets (b), (c)).

The principled model is checked against Mitsuba 3's own ``principled``
plugin (``eval`` at random direction pairs), the writers against their real
consumers (MaterialX's validation, pygltflib, ``mi.load_string``).  Mitsuba
is the ``gonio[mitsuba]`` extra, which the test install includes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gonio.export import analytic
from gonio.export.analytic import FitError, MaterialParams, fit_table, model_brdf, model_table
from gonio.export.gltf_material import GltfError, read_gltf, write_gltf
from gonio.export.materialx_doc import MaterialXError, validate_materialx, write_materialx
from gonio.export.mitsuba_scene import mitsuba_bsdf_dict, mitsuba_scene_xml, render_direct, write_mitsuba_scene
from gonio.reconstruction.grid import TABLE_SHAPE
from gonio.reconstruction.metrics import render_psnr

from cli_support import assert_one_line_error, run_gonio, strict_json

PAINT = MaterialParams(base_color=(0.6, 0.2, 0.1), metallic=0.0, roughness=0.3, specular=0.5)
EVERYTHING = MaterialParams(base_color=(0.3, 0.5, 0.2), metallic=0.3, roughness=0.5, specular=0.8, sheen=0.6,
                            clearcoat=0.7, clearcoat_gloss=0.6)
GOLD = MaterialParams(base_color=(0.9, 0.7, 0.3), metallic=1.0, roughness=0.2)


def _directions(rng, n):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.05
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _mitsuba():
    pytest.importorskip("mitsuba")
    from gonio.export.mitsuba_render import load_mitsuba

    return load_mitsuba()


@pytest.mark.parametrize("params", [PAINT, EVERYTHING, GOLD], ids=["paint", "every-lobe", "metal"])
def test_principled_model_is_mitsubas_principled_plugin(params):
    mi = _mitsuba()
    rng = np.random.default_rng(3)
    wi, wo = _directions(rng, 400), _directions(rng, 400)
    ours = model_brdf(params, wi, wo)
    plugin = mi.load_dict(mitsuba_bsdf_dict(params))
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    theirs = np.empty_like(ours)
    for n in range(len(wi)):
        si.wi = mi.Vector3f(*wi[n])
        # Mitsuba's eval includes cos(theta_o); the BRDF does not.
        theirs[n] = np.array(plugin.eval(ctx, si, mi.Vector3f(*wo[n]))) / wo[n, 2]
    np.testing.assert_allclose(ours, theirs, rtol=2e-4, atol=1e-7)


def test_direct_render_of_a_model_is_the_protocol_render_of_its_table_up_to_the_grid():
    from gonio.export.mitsuba_render import render_psnr_of_images
    from gonio.reconstruction.metrics import render_all

    direct = render_direct(PAINT)
    assert min(render_psnr_of_images(direct, render_all(model_table(PAINT)))) > 40.0
    assert direct[0].shape == (256, 256, 3) and direct[0][0, 0].tolist() == [0.0, 0.0, 0.0]


def test_ggx_model_is_reciprocal_lambert_in_the_limit_and_conserves_energy():
    rng = np.random.default_rng(4)
    wi, wo = _directions(rng, 300), _directions(rng, 300)
    p = MaterialParams(base_color=(0.8, 0.5, 0.2), metallic=0.4, roughness=0.35, model="ggx")
    np.testing.assert_allclose(model_brdf(p, wi, wo), model_brdf(p, wo, wi), rtol=1e-12)
    # Nearly no specular reflectance and a rough lobe: the diffuse base_color / pi remains.
    matte = MaterialParams(base_color=(0.5, 0.4, 0.3), roughness=1.0, specular=0.01, model="ggx")
    normal = np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(model_brdf(matte, normal, normal)[0], np.array([0.5, 0.4, 0.3]) / np.pi, rtol=0.01)
    # Directional albedo of a white metal at 45 degrees (Monte Carlo, cosine-weighted): below 1.
    white = MaterialParams(base_color=(1.0, 1.0, 1.0), metallic=1.0, roughness=0.5, model="ggx")
    u = rng.random((200_000, 2))
    r, phi = np.sqrt(u[:, 0]), 2 * np.pi * u[:, 1]
    wo = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], axis=1)
    wi = np.tile([np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)], (len(wo), 1))
    albedo = np.mean(model_brdf(white, wi, wo), axis=0) * np.pi
    assert np.all(albedo < 1.0) and np.all(albedo > 0.7), albedo


def test_model_table_marks_the_horizon_missing_and_matches_the_brdf():
    table = model_table(PAINT)
    assert table.shape == TABLE_SHAPE
    from gonio.reconstruction.geometry import geometric_valid_mask

    valid = geometric_valid_mask()
    assert np.all(table[~valid] < 0) and np.all(table[valid] >= 0)
    # The cell (theta_h 0, theta_d 0) is normal incidence and view.
    normal = np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(table[0, 0, 0], model_brdf(PAINT, normal, normal)[0], rtol=1e-9)


@pytest.mark.parametrize("truth", [
    MaterialParams(base_color=(0.5, 0.1, 0.05), metallic=0.0, roughness=0.4, specular=0.5),
    MaterialParams(base_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.3, specular=0.5, model="ggx"),
], ids=["principled-paint", "ggx-metal"])
def test_fit_recovers_the_parameters_of_a_model_table(truth):
    table = model_table(truth)
    fit = fit_table(table, model=truth.model)
    assert fit.params.model == truth.model
    assert fit.render_psnr > 40.0, fit
    assert fit.log_rmse < 0.01, fit
    np.testing.assert_allclose(fit.params.base_color, truth.base_color, atol=0.03)
    assert abs(fit.params.roughness - truth.roughness) < 0.03
    assert abs(fit.params.metallic - truth.metallic) < 0.05
    assert fit.cells == analytic.DEFAULT_CELLS and fit.seconds > 0


def test_fit_of_a_measured_paint_and_mitsuba_agree_on_its_parameters():
    _mitsuba()
    from gonio.export.mitsuba_scene import render_check
    from gonio.reconstruction.materials import material_table

    table = material_table("merl/dark-red-paint")
    fit = fit_table(table)
    assert fit.render_psnr > 35.0, fit
    # Metric 1 of the fit is its model table against the table (only the rendered cells are computed).
    assert abs(render_psnr(table, model_table(fit.params)) - fit.render_psnr) < 1e-9
    check = render_check(fit.params, table)
    # Mitsuba's principled plugin and our model give the same images (to float32) ...
    assert check["mitsuba_vs_direct_psnr"] > 90.0, check
    assert abs(check["difference_db"]) < 0.01, check
    # ... and through the MERL grid, which holds each cell's value at its lower corner, still close.
    assert check["mitsuba_vs_model_psnr"] > 45.0, check
    assert abs(check["table_difference_db"]) < 1.5, check
    assert check["model_vs_table_psnr"] == pytest.approx(fit.render_psnr)


def test_fit_and_params_refuse_bad_input():
    good = model_table(PAINT)
    with pytest.raises(FitError, match="unknown model 'phong'"):
        fit_table(good, model="phong")
    with pytest.raises(FitError, match=r"shape \(90, 90, 180, 3\)"):
        fit_table(good[:45])
    nan = good.copy()
    nan[3, 4, 5, 1] = np.nan
    with pytest.raises(FitError, match="NaN"):
        fit_table(nan)
    with pytest.raises(FitError, match="no valid"):
        fit_table(np.full(TABLE_SHAPE, -1.0))
    with pytest.raises(FitError, match="at least 100"):
        fit_table(good, cells=5)
    with pytest.raises(FitError, match=r"roughness must be a number in \[0, 1\]"):
        MaterialParams(roughness=1.5)
    with pytest.raises(FitError, match="3 channels"):
        MaterialParams(base_color=(0.1, 0.2))
    with pytest.raises(FitError, match="no sheen or clearcoat"):
        MaterialParams(clearcoat=0.5, model="ggx")
    with pytest.raises(FitError, match="bad material parameters"):
        MaterialParams.from_dict({"base_color": "red"})
    assert MaterialParams.from_dict(EVERYTHING.to_dict()) == EVERYTHING


def test_materialx_document_validates_and_carries_the_parameters(tmp_path):
    import MaterialX as mx

    path = tmp_path / "paint.mtlx"
    write_materialx(EVERYTHING, path, provenance={"source": "merl/dark-red-paint"})
    text = path.read_text(encoding="utf-8")
    validate_materialx(text)
    doc = mx.createDocument()
    mx.readFromXmlString(doc, text)
    shader = doc.getNode("SR_gonio")
    assert shader.getCategory() == "standard_surface"
    assert shader.getInputValue("metalness") == pytest.approx(0.3)
    assert shader.getInputValue("specular_roughness") == pytest.approx(0.5)
    assert shader.getInputValue("specular_IOR") == pytest.approx(EVERYTHING.eta, rel=1e-5)
    assert json.loads(doc.getAttribute("gonio_provenance")) == {"source": "merl/dark-red-paint"}
    assert doc.getMaterialNodes()[0].getName() == "M_gonio"


@pytest.mark.parametrize("damage, message", [
    (lambda t: t.replace("standard_surface", "standard_surfacez"), "no definition"),
    (lambda t: t.replace('name="metalness" type="float" value="0.3"', 'name="metalness" type="float" value="x"'),
     "does not validate"),
    (lambda t: t[: len(t) // 2], "not a MaterialX document"),
])
def test_materialx_validation_refuses_a_broken_document(tmp_path, damage, message):
    path = tmp_path / "paint.mtlx"
    write_materialx(EVERYTHING, path)
    with pytest.raises(MaterialXError, match=message):
        validate_materialx(damage(path.read_text(encoding="utf-8")))


def test_gltf_file_loads_with_pygltflib_and_reads_back(tmp_path):
    import pygltflib

    path = tmp_path / "paint.gltf"
    write_gltf(EVERYTHING, path, provenance={"source": "x"})
    asset = pygltflib.GLTF2().load(str(path))
    assert asset.asset.version == "2.0" and len(asset.materials) == 1
    material = asset.materials[0]
    assert material.pbrMetallicRoughness.baseColorFactor == [0.3, 0.5, 0.2, 1.0]
    assert set(asset.extensionsUsed) == {"KHR_materials_ior", "KHR_materials_sheen", "KHR_materials_clearcoat"}
    assert material.extras["gonio"]["provenance"] == {"source": "x"}
    back = read_gltf(path)
    for name in ("metallic", "roughness", "specular", "sheen", "clearcoat", "clearcoat_gloss"):
        assert getattr(back, name) == pytest.approx(getattr(EVERYTHING, name), abs=1e-9), name
    write_gltf(GOLD, path)
    assert "KHR_materials_clearcoat" not in path.read_text(encoding="utf-8")


def test_gltf_reader_refuses_what_is_not_a_material(tmp_path):
    path = tmp_path / "paint.gltf"
    write_gltf(PAINT, path)
    text = path.read_text(encoding="utf-8")
    (tmp_path / "cut.gltf").write_text(text[: len(text) // 2], encoding="utf-8")
    with pytest.raises(GltfError, match="not a glTF 2.0 file"):
        read_gltf(tmp_path / "cut.gltf")
    (tmp_path / "empty.gltf").write_text('{"asset": {"version": "2.0"}}', encoding="utf-8")
    with pytest.raises(GltfError, match="no material"):
        read_gltf(tmp_path / "empty.gltf")


def test_mitsuba_fragment_loads_and_is_the_same_bsdf(tmp_path):
    mi = _mitsuba()
    path = tmp_path / "paint.xml"
    write_mitsuba_scene(EVERYTHING, path, provenance={"note": "a -- b"})
    text = path.read_text(encoding="utf-8")
    assert "gonio provenance" in text
    from_xml = mi.load_string(text)
    from_dict = mi.load_dict(mitsuba_bsdf_dict(EVERYTHING))
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(0.3, 0.1, 0.95)
    wo = mi.Vector3f(-0.4, 0.2, 0.89)
    assert np.allclose(np.array(from_xml.eval(ctx, si, wo)), np.array(from_dict.eval(ctx, si, wo)), rtol=1e-6)
    assert "ggx" in mitsuba_scene_xml(MaterialParams(model="ggx"))


def _in_process(capsys, *argv):
    """``gonio ARGV`` run by :func:`gonio.cli.main` in this process, as a CompletedProcess-like result."""
    from types import SimpleNamespace

    from gonio.cli import main

    capsys.readouterr()
    status = main(list(argv))
    captured = capsys.readouterr()
    return SimpleNamespace(returncode=status, stdout=captured.out, stderr=captured.err)


def test_gonio_fit_command_writes_each_format_and_refuses_bad_options(tmp_path, capsys):
    out = tmp_path / "plastic.mtlx"
    result = run_gonio("fit", "glossy-plastic", "--model", "ggx", "--cells", "500", "--format", "materialx",
                       "-o", str(out), "--json")
    assert result.returncode == 0, result.stderr
    data = strict_json(result.stdout)
    assert data["model"] == "ggx" and data["output"] == str(out) and data["cells"] == 500
    assert data["render_psnr"] > 25.0
    validate_materialx(out.read_text(encoding="utf-8"))
    assert "render_psnr_against_table" in out.read_text(encoding="utf-8")  # the provenance record is inside
    assert Path(data["sidecar"]).is_file()
    assert_one_line_error(_in_process(capsys, "fit", "glossy-plastic", "--format", "gltf"), "--format and -o")
    assert_one_line_error(_in_process(capsys, "fit", str(tmp_path / "missing.binary")), "missing.binary")
    assert_one_line_error(_in_process(capsys, "fit", "glossy-plastic", "--format", "gltf", "-o",
                                      str(tmp_path / "no" / "x")), "does not exist")
    assert_one_line_error(_in_process(capsys, "fit", "glossy-plastic", "--model", "phong"), "phong")
    text = _in_process(capsys, "fit", "glossy-plastic", "--model", "ggx", "--cells", "500", "--format",
                       "mitsuba-scene", "-o", str(tmp_path / "plastic.xml"))
    assert text.returncode == 0 and "render PSNR (metric 1)" in text.stdout and "wrote" in text.stdout
