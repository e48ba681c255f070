"""Mitsuba 3 export: the sphere renderer, the ``.bsdf`` tensor writer/reader, and the bench check.

Every test renders through the real Mitsuba 3 ``scalar_rgb`` plugins; the
module is skipped only when the ``gonio[mitsuba]`` extra is not installed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.errors import GonioError
from gonio.reconstruction import metrics

pytest.importorskip("mitsuba")

from gonio.export import mitsuba_render
from gonio.export.mitsuba_render import (
    MitsubaLoadError,
    mitsuba_per_image_psnr,
    render_all_mitsuba,
    render_sphere_mitsuba,
)

DIFFUSE_RGB = (0.5, 0.3, 0.2)


def _diffuse_bsdf():
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(DIFFUSE_RGB)}}


def _lambert_table():
    table = np.empty((90, 90, 180, 3))
    table[:] = np.asarray(DIFFUSE_RGB) / math.pi
    return table


def test_mitsuba_diffuse_render_matches_gonio_pixel_for_pixel():
    """A Lambertian is the one BSDF both renderers give exactly: same pixels lit, same values."""
    images = render_all_mitsuba(_diffuse_bsdf())
    reference = metrics.render_all(_lambert_table())
    for image, ref in zip(images, reference):
        assert image.shape == (256, 256, 3)
        np.testing.assert_array_equal(image > 0, ref > 0)
        np.testing.assert_allclose(image, ref, rtol=1e-5, atol=1e-7)
    assert min(mitsuba_per_image_psnr(_lambert_table(), _diffuse_bsdf())) > 100.0


def test_render_psnr_sees_a_wrong_colour():
    """Metric 1 must drop for a BSDF that is not the table (here twice as bright)."""
    brighter = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [2 * v for v in DIFFUSE_RGB]}}
    db = mitsuba_render.mitsuba_render_psnr(_lambert_table(), brighter)
    assert 5.0 < db < 30.0


def test_principled_renders_for_the_fit_check():
    """H2's fitted model goes through the same renderer: it must give a lit, finite, sharper-when-smoother image."""
    def principled(roughness):
        return {"type": "principled", "base_color": {"type": "rgb", "value": [0.6, 0.2, 0.1]}, "roughness": roughness}

    smooth = render_sphere_mitsuba(principled(0.1), 0)
    rough = render_sphere_mitsuba(principled(0.6), 0)
    lit = np.zeros(256 * 256, dtype=bool)
    lit[metrics.sphere_geometry().lit_pixels[0]] = True
    lit = lit.reshape(256, 256)
    for image in (smooth, rough):
        assert np.all(np.isfinite(image)) and np.all(image[~lit] == 0) and np.all(image[lit].sum(axis=-1) > 0)
    assert smooth.max() > 3 * rough.max()


def test_light_index_and_bad_bsdf_are_clear_errors():
    with pytest.raises(ValueError, match="light_index"):
        render_sphere_mitsuba(_diffuse_bsdf(), 3)
    with pytest.raises(MitsubaLoadError, match="plugin dict"):
        render_sphere_mitsuba("diffuse", 0)
    with pytest.raises(MitsubaLoadError, match="no-such-plugin"):
        render_sphere_mitsuba({"type": "no-such-plugin"}, 0)
    with pytest.raises(GonioError, match="could not load"):
        render_sphere_mitsuba({"type": "measured", "filename": "/nonexistent/x.bsdf"}, 0)


# --- The tensor container -------------------------------------------------------------------------

from gonio.export import warp2d  # noqa: E402
from gonio.export.mitsuba_bsdf import (  # noqa: E402
    BsdfFormatError,
    bsdf_check,
    eval_bsdf,
    read_bsdf,
    read_bsdf_description,
    write_bsdf,
)
from gonio.export.tensor_file import TensorFileError, read_tensor_file, write_tensor_file  # noqa: E402
from gonio.reconstruction.geometry import geometric_valid_mask  # noqa: E402
from gonio.reconstruction.materials import material_table  # noqa: E402

SMALL = {"theta_i_count": 10, "sample_resolution": 24}


def test_tensor_file_round_trip_and_mitsubas_own_reader_agrees(tmp_path):
    from mitsuba.python import tensor_io

    fields = {
        "text": "héllo",
        "f32": np.arange(24, dtype=np.float32).reshape(2, 3, 4),
        "u8": np.array([7], dtype=np.uint8),
        "f64": np.linspace(0, 1, 5),
    }
    path = tmp_path / "x.tensor"
    write_tensor_file(path, fields)
    ours = read_tensor_file(path)
    theirs = tensor_io.read(str(path))
    assert bytes(ours["text"]).decode() == "héllo"
    for name in ("f32", "u8", "f64"):
        np.testing.assert_array_equal(ours[name], fields[name])
        np.testing.assert_array_equal(theirs[name], fields[name])
        assert ours[name].dtype == fields[name].dtype


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda b: b[:10], "too short"),
        (lambda b: b"not_a_tensor" + b[12:], "not a Mitsuba tensor file"),
        (lambda b: b[:12] + bytes([2, 0]) + b[14:], "version 2.0"),
        (lambda b: b[:14] + (10 ** 6).to_bytes(4, "little") + b[18:], "garbled"),
        (lambda b: b[:60], "cut short|truncated"),
        (lambda b: b[:-8], "truncated"),
    ],
)
def test_tensor_file_damage_is_a_clear_error(tmp_path, damage, message):
    path = tmp_path / "x.tensor"
    write_tensor_file(path, {"a": np.zeros((4, 4), dtype=np.float32), "b": np.ones(3, dtype=np.float32)})
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(TensorFileError, match=message):
        read_tensor_file(path)


def test_tensor_file_refuses_what_it_cannot_hold(tmp_path):
    with pytest.raises(TensorFileError, match="bool"):
        write_tensor_file(tmp_path / "x", {"mask": np.zeros(3, dtype=bool)})
    with pytest.raises(TensorFileError, match="cannot be read"):
        read_tensor_file(tmp_path / "missing.bsdf")


# --- The warp: our numpy port against Mitsuba's own Marginal2D --------------------------------------


def test_marginal_warp_matches_mitsuba_both_ways():
    import mitsuba as mi

    mitsuba_render.load_mitsuba()
    rng = np.random.default_rng(3)
    n_theta, h, w = 4, 6, 9
    data = (rng.random((1, n_theta, h, w)) + 0.05).astype(np.float32)
    thetas = np.linspace(0.0, 1.5, n_theta).astype(np.float32)
    theirs = mi.MarginalContinuous2D2(data, param_values=[[0.0], thetas.tolist()])
    ours = warp2d.MarginalWarp(data.reshape(n_theta, h, w).astype(float))
    points = rng.random((40, 2))
    params = rng.random(40) * 1.5
    inverted = ours.invert(points, warp2d.slice_weights([[0.0], thetas], [np.zeros(40), params]))
    for k in range(40):
        expected, _ = theirs.invert(mi.Point2f(*points[k]), [0.0, float(params[k])])
        np.testing.assert_allclose(inverted[k], np.array(expected), atol=1e-5)
    exact = [(np.full(40, 2), np.ones(40))]
    warped = ours.sample(points, exact)
    for k in range(40):
        expected, _ = theirs.sample(mi.Point2f(*points[k]), [0.0, float(thetas[2])])
        np.testing.assert_allclose(warped[k], np.array(expected), atol=1e-4)
    np.testing.assert_allclose(ours.invert(warped, exact), points, atol=1e-9)


# --- write_bsdf / read_bsdf -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def chrome():
    return material_table("merl/chrome-steel")


@pytest.fixture(scope="module")
def small_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("bsdf") / "paint.bsdf"
    write_bsdf(material_table("merl/dark-red-paint"), path, metadata={"source": "merl/dark-red-paint", "n": 1}, **SMALL)
    return path


def _random_hemisphere(rng, n):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 1e-3
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_our_reader_evaluates_a_file_as_mitsubas_plugin_does(small_file):
    """The reader is only a round trip of the *format* if it is the plugin's eval; check it against Mitsuba."""
    mi = mitsuba_render.load_mitsuba()
    plugin = mitsuba_render.load_bsdf({"type": "measured", "filename": str(small_file)})
    rng = np.random.default_rng(0)
    wi, wo = _random_hemisphere(rng, 200), _random_hemisphere(rng, 200)
    wo[:5, 2] *= -1  # below the horizon: both say 0
    ours = eval_bsdf(small_file, wi, wo)
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    theirs = np.empty_like(ours)
    for k in range(200):
        si.wi = mi.Vector3f(*wi[k])
        theirs[k] = plugin.eval(ctx, si, mi.Vector3f(*wo[k]))
    assert np.all(theirs[:5] == 0) and np.all(ours[:5] == 0)
    assert np.all(theirs[5:] > 0)
    np.testing.assert_allclose(ours, theirs, rtol=2e-3, atol=1e-6 * theirs.max())


def test_mitsuba_importance_sampling_of_a_file_is_unbiased(small_file):
    """A path tracer samples the file (luminance and VNDF tables), not only evaluates it.

    The albedo ``int f cos dwo`` from Mitsuba's ``sample`` weights must equal the integral of our
    evaluation over the half-vector square (``dwo = 4 (wi . m) 2 pi^2 u sin(theta_m) du dv``): it
    fails if the sampler cannot reach part of the hemisphere where f > 0 (a zero in the written
    ``vndf`` or ``luminance`` densities), which eval-only renders would never show.
    """
    mi = mitsuba_render.load_mitsuba()
    plugin = mitsuba_render.load_bsdf({"type": "measured", "filename": str(small_file)})
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    rng = np.random.default_rng(5)
    n = 500
    u = (np.arange(n) + 0.5) / n
    grid_u, grid_v = (a.reshape(-1) for a in np.meshgrid(u, u))
    theta_m, phi_m = grid_u ** 2 * math.pi / 2, (2 * grid_v - 1) * math.pi
    m = np.stack([np.sin(theta_m) * np.cos(phi_m), np.sin(theta_m) * np.sin(phi_m), np.cos(theta_m)], axis=-1)
    for theta_i in (0.4, 1.2):
        wi = np.array([math.sin(theta_i), 0.0, math.cos(theta_i)])
        si.wi = mi.Vector3f(*wi)
        sampled = np.mean([np.array(plugin.sample(ctx, si, 0.5, mi.Point2f(*rng.random(2)))[1]) for _ in range(4000)],
                          axis=0)
        cos_m = m @ wi
        wo = 2 * cos_m[:, None] * m - wi
        ok = (cos_m > 0) & (wo[:, 2] > 0)
        values = np.zeros((len(m), 3))
        values[ok] = eval_bsdf(small_file, np.broadcast_to(wi, (ok.sum(), 3)), wo[ok])
        jacobian = 4 * cos_m * 2 * math.pi ** 2 * grid_u * np.sin(theta_m)
        quadrature = np.mean(values * jacobian[:, None], axis=0)
        np.testing.assert_allclose(sampled, quadrature, rtol=0.03)


def test_metadata_travels_in_the_description(small_file):
    record = read_bsdf_description(small_file)
    assert record["metadata"] == {"source": "merl/dark-red-paint", "n": 1}
    assert record["written_by"] == "gonio"


def test_read_bsdf_gives_a_merl_table_close_to_the_original(small_file):
    table = material_table("merl/dark-red-paint")
    back = read_bsdf(small_file)
    assert back.shape == (90, 90, 180, 3)
    valid = geometric_valid_mask()
    assert np.all(back[~valid] == -1.0) and np.all(back[valid] >= 0.0)
    # Even at this coarse test resolution (10 elevations, 24 x 24) the paint survives; far from black or 2x.
    assert metrics.render_psnr(table, back) > 30.0
    assert metrics.render_psnr(table, back) > metrics.render_psnr(table, 2 * table) + 8.0


def test_seed_chrome_steel_meets_target_a_and_round_trips(chrome, tmp_path):
    """Target (a) on the hardest seed material, at the default resolution; (d) via our reader."""
    row = bsdf_check(chrome, tmp_path, name="chrome-steel", metadata={"material": "chrome-steel"})
    assert row["render_psnr"] >= 35.0, row
    assert row["reader_vs_mitsuba_psnr"] > 80.0, row
    assert row["roundtrip_psnr"] >= 35.0, row
    assert row["bytes"] == (tmp_path / "chrome-steel.bsdf").stat().st_size
    assert len(row["render_psnr_per_light"]) == 3


def test_a_real_scene_render_agrees_with_the_per_pixel_render(small_file):
    """Sphere, orthographic camera down -z, directional light: Mitsuba's path matches the protocol image."""
    mi = mitsuba_render.load_mitsuba()
    light = np.asarray(metrics.LIGHTS[0])
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {
            "type": "orthographic",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 256, "height": 256, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 8},
        },
        "sphere": {"type": "sphere", "bsdf": {"type": "measured", "filename": str(small_file)}},
        "light": {"type": "directional", "direction": (-light).tolist(), "irradiance": {"type": "rgb", "value": 1.0}},
    })
    image = np.array(mi.render(scene))[..., :3]
    ours = render_sphere_mitsuba({"type": "measured", "filename": str(small_file)}, 0)
    (db,) = mitsuba_render.render_psnr_of_images([ours], [image])
    (mirrored,) = mitsuba_render.render_psnr_of_images([ours], [image[:, ::-1]])
    assert db > 35.0 and mirrored < db - 15.0


# --- bad input ------------------------------------------------------------------------------------


def test_write_bsdf_refuses_bad_tables_and_metadata(tmp_path):
    good = _lambert_table()
    with pytest.raises(BsdfFormatError, match="shape"):
        write_bsdf(np.zeros((90, 90, 90, 3)), tmp_path / "x.bsdf")
    bad = good.copy()
    bad[3, 4, 5, 1] = np.nan
    with pytest.raises(BsdfFormatError, match="NaN"):
        write_bsdf(bad, tmp_path / "x.bsdf")
    with pytest.raises(BsdfFormatError, match="no positive"):
        write_bsdf(-np.ones((90, 90, 180, 3)), tmp_path / "x.bsdf")
    with pytest.raises(BsdfFormatError, match="JSON"):
        write_bsdf(good, tmp_path / "x.bsdf", metadata={"when": object()})
    with pytest.raises(BsdfFormatError, match="must be a dict"):
        write_bsdf(good, tmp_path / "x.bsdf", metadata=["not", "a", "record"])
    assert not (tmp_path / "x.bsdf").exists()
    # numpy scalars and an infinite PSNR are made JSON-safe, as everywhere in gonio
    write_bsdf(good, tmp_path / "ok.bsdf", metadata={"psnr": math.inf, "n": np.int64(3)}, **SMALL)
    assert read_bsdf_description(tmp_path / "ok.bsdf")["metadata"] == {"psnr": None, "n": 3}


def _rewrite(small_file, tmp_path, **changes):
    fields = {name: np.array(value) for name, value in read_tensor_file(small_file).items()}
    for name, value in changes.items():
        if value is None:
            del fields[name]
        else:
            fields[name] = value
    path = tmp_path / "changed.bsdf"
    write_tensor_file(path, fields)
    return path


def test_read_bsdf_errors_name_the_fault(small_file, tmp_path):
    truncated = tmp_path / "cut.bsdf"
    truncated.write_bytes(small_file.read_bytes()[: small_file.stat().st_size // 2])
    with pytest.raises(BsdfFormatError, match="truncated"):
        read_bsdf(truncated)
    merl_like = tmp_path / "paint.binary"
    merl_like.write_bytes(np.array([90, 90, 180], dtype="<i4").tobytes() + bytes(400))
    with pytest.raises(BsdfFormatError, match="not a Mitsuba tensor file"):
        read_bsdf(merl_like)
    with pytest.raises(BsdfFormatError, match="no field rgb"):
        read_bsdf(_rewrite(small_file, tmp_path, rgb=None))
    with pytest.raises(BsdfFormatError, match="spectral"):
        read_bsdf(_rewrite(small_file, tmp_path, wavelengths=np.linspace(400, 700, 3).astype(np.float32)))
    with pytest.raises(BsdfFormatError, match="do not fit"):
        read_bsdf(_rewrite(small_file, tmp_path, theta_i=np.linspace(0, 1.5, 7).astype(np.float32)))
    with pytest.raises(BsdfFormatError, match="float32"):
        read_bsdf(_rewrite(small_file, tmp_path, ndf=np.ones((2, 91))))
    fields = read_tensor_file(small_file)
    three = {name: np.repeat(fields[name], 3, axis=0) for name in ("vndf", "luminance", "rgb")}
    with pytest.raises(BsdfFormatError, match="anisotropic"):
        read_bsdf(_rewrite(small_file, tmp_path, phi_i=np.array([-3.0, 0.0, 3.0], dtype=np.float32), **three))
    rgb = np.array(fields["rgb"])
    rgb[0, 3, 1, 5, 5] = np.nan
    with pytest.raises(BsdfFormatError, match="'rgb' holds NaN"):
        read_bsdf(_rewrite(small_file, tmp_path, rgb=rgb))
    # Mitsuba maps the file without checking that fields lie inside it: we refuse it before Mitsuba sees it.
    with pytest.raises(MitsubaLoadError, match="cut.bsdf.*truncated"):
        render_sphere_mitsuba({"type": "measured", "filename": str(truncated)}, 0)


def test_without_mitsuba_the_error_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mitsuba", None)
    with pytest.raises(mitsuba_render.MitsubaUnavailableError, match=r"pip install gonio\[mitsuba\]"):
        mitsuba_render.load_mitsuba()


def test_importing_the_exporters_does_not_import_mitsuba():
    import subprocess
    import sys

    code = (
        "import sys, gonio.export.mitsuba_bsdf, gonio.export.mitsuba_render; "
        "sys.exit(1 if 'mitsuba' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
