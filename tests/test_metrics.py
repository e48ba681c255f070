"""The evaluation protocol (EVALUATION.md) against its hand-checked cases.

The by-hand references here are written from the protocol's text, pixel by
pixel in plain Python, not from the module's code, so that a misreading of
the protocol in ``metrics.py`` shows up as a disagreement.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from gonio.reconstruction import metrics
from gonio.reconstruction.geometry import geometric_valid_mask, lookup_nearest
from gonio.reconstruction.grid import TABLE_SHAPE, cell_angles

SIZE = 256
LIGHTS_RAW = ((1.0, 1.0, 2.0), (-1.0, 0.2, 0.3), (0.0, 0.6, -0.8))


def _unit(v):
    n = math.sqrt(sum(c * c for c in v))
    return tuple(c / n for c in v)


def _pixel(i, j):
    """Centre (x, y) of pixel (row i, column j), as the protocol defines it."""
    return -1.0 + (j + 0.5) * 2.0 / SIZE, 1.0 - (i + 0.5) * 2.0 / SIZE


def _t(value, e):
    return min(max(value / e, 0.0), 1.0) ** (1.0 / 2.2)


# ---------------------------------------------------------------- synthetic tables


def _constant_table(albedo=(0.2, 0.1, 0.05)):
    """A Lambertian table with no missing cell: its render is albedo * max(0, n.L)."""
    return np.broadcast_to(np.asarray(albedo, float), TABLE_SHAPE).copy()


@functools.lru_cache(maxsize=1)
def _glossy_table_cached():
    """Diffuse + a theta_h lobe + a Fresnel-like theta_d rise, missing cells -1."""
    theta_h, theta_d, phi_d = cell_angles()
    diffuse = np.array([0.15, 0.08, 0.03])
    lobe = np.exp(-((theta_h / 0.15) ** 2))[..., None] * np.array([2.0, 2.2, 2.5])
    fresnel = (1 - np.cos(theta_d)) ** 5 + 0 * phi_d
    table = diffuse + lobe + 0.3 * fresnel[..., None]
    table = np.broadcast_to(table, TABLE_SHAPE).copy()
    table[~geometric_valid_mask()] = -1.0
    table.setflags(write=False)
    return table


@pytest.fixture
def glossy():
    return _glossy_table_cached()


# ---------------------------------------------------------------- geometry and renders


def test_lights_are_unit():
    for light, raw in zip(metrics.LIGHTS, LIGHTS_RAW):
        assert np.allclose(light, _unit(raw))


def test_sphere_mask_and_normals():
    geom = metrics.sphere_geometry()
    assert geom.mask.shape == (SIZE, SIZE)
    for i, j in [(0, 0), (128, 128), (127, 0), (5, 100), (200, 37)]:
        x, y = _pixel(i, j)
        on = x * x + y * y < 1
        assert geom.mask[i, j] == on
        if on:
            assert np.allclose(geom.normals[i, j], (x, y, math.sqrt(1 - x * x - y * y)))
    assert metrics.sphere_geometry() is geom  # cached


def test_render_pixels_by_hand(glossy):
    """A few pixels of each render, each via the official lookup in a different tangent frame."""
    images = metrics.render_all(glossy)
    rng = np.random.default_rng(1)
    for index, light in enumerate(LIGHTS_RAW):
        light = np.array(_unit(light))
        for _ in range(40):
            i, j = rng.integers(0, SIZE, size=2)
            x, y = _pixel(i, j)
            if x * x + y * y >= 1:
                assert np.all(images[index][i, j] == 0)
                continue
            n = np.array([x, y, math.sqrt(1 - x * x - y * y)])
            cos = float(n @ light)
            if cos <= 0:
                assert np.all(images[index][i, j] == 0)
                continue
            # A frame built from the world y axis (the module uses x).
            t = np.cross(n, [0.0, 1.0, 0.0])
            t /= np.linalg.norm(t)
            b = np.cross(n, t)
            wi = np.array([t @ light, b @ light, n @ light])
            wo = np.array([t[2], b[2], n[2]])
            rho = np.maximum(lookup_nearest(glossy, wi, wo), 0.0)
            assert np.allclose(images[index][i, j], rho * cos, rtol=1e-12, atol=0)


def test_render_off_sphere_and_unlit_is_zero(glossy):
    geom = metrics.sphere_geometry()
    for image in metrics.render_all(glossy):
        assert image.shape == (SIZE, SIZE, 3)
        assert np.all(image[~geom.mask] == 0)
        assert np.all(image >= 0)


def test_missing_cells_render_as_zero(glossy):
    """Reading -1 from a cell must give a black pixel, not a negative one."""
    holes = glossy.copy()
    holes[:, 45:] = -1.0
    for image in metrics.render_all(holes):
        assert np.all(image >= 0)


def test_exposure_counts_unlit_sphere_pixels():
    """Literal reading: all sphere pixels, lit or not, all channels; no background."""
    table = _constant_table()
    image = metrics.render_sphere(table, 2)  # L3: most sphere pixels are unlit (zero)
    values = []
    for i in range(SIZE):
        for j in range(SIZE):
            x, y = _pixel(i, j)
            if x * x + y * y < 1:
                values.extend(image[i, j])
    assert metrics.exposure(image) == pytest.approx(float(np.percentile(values, 99)), rel=1e-12)


def test_tone_map():
    assert np.allclose(metrics.tone_map([0.0, 0.5, 1.0, 3.0, -1.0], 2.0),
                       [0.0, 0.25 ** (1 / 2.2), 0.5 ** (1 / 2.2), 1.0, 0.0])


# ---------------------------------------------------------------- hand-checked cases


def test_table_against_itself(glossy):
    result = metrics.evaluate(glossy, glossy)
    assert result == {"render_psnr": math.inf, "paper_psnr": math.inf, "log_rmse": 0.0}
    assert metrics.render_psnr(glossy, glossy) == math.inf
    assert metrics.paper_psnr(glossy, glossy) == math.inf
    assert metrics.log_rmse(glossy, glossy) == 0.0


def test_times_two_by_hand():
    """Metrics 1 and 2 of a Lambertian table x2, pixel by pixel from the protocol's text.

    For a constant albedo the render needs no lookup: value = albedo * max(0, n.L),
    so t(2x) - t(x) can be written down directly.
    """
    albedo = (0.2, 0.1, 0.05)
    table = _constant_table(albedo)
    psnr1, psnr2 = [], []
    for raw in LIGHTS_RAW:
        light = _unit(raw)
        ref = {}
        for i in range(SIZE):
            for j in range(SIZE):
                x, y = _pixel(i, j)
                if x * x + y * y < 1:
                    z = math.sqrt(1 - x * x - y * y)
                    cos = max(0.0, x * light[0] + y * light[1] + z * light[2])
                    ref[i, j] = [a * cos for a in albedo]
        e = float(np.percentile([v for px in ref.values() for v in px], 99))
        se1 = se2 = 0.0
        for px in ref.values():
            for v in px:
                d = _t(2 * v, e) - _t(v, e)
                se1 += d * d
                d8 = round(255 * _t(2 * v, e)) - round(255 * _t(v, e))
                se2 += d8 * d8
        psnr1.append(10 * math.log10(1 / (se1 / (3 * len(ref)))))
        # Background pixels are zero in both: they count in the mean, not in the sum.
        psnr2.append(10 * math.log10(255 ** 2 / (se2 / (3 * SIZE * SIZE))))
    result = metrics.evaluate(table, 2 * table)
    assert result["render_psnr"] == pytest.approx(sum(psnr1) / 3, abs=1e-9)
    assert result["paper_psnr"] == pytest.approx(sum(psnr2) / 3, abs=1e-9)
    assert metrics.per_image_render_psnr(table, 2 * table) == pytest.approx(psnr1, abs=1e-9)


def test_times_two_few_pixels(glossy):
    """t(2x) - t(x) at a few pixels of a glossy table equals the tone-mapped render difference."""
    ref_images = metrics.render_all(glossy)
    cand_images = metrics.render_all(2 * glossy)
    for ref, cand in zip(ref_images, cand_images):
        e = metrics.exposure(ref)
        for i, j in [(60, 190), (128, 128), (100, 40), (10, 128), (240, 128)]:
            for c in range(3):
                by_hand = _t(2 * ref[i, j, c], e) - _t(ref[i, j, c], e)
                code = metrics.tone_map(cand[i, j, c], e) - metrics.tone_map(ref[i, j, c], e)
                assert code == pytest.approx(by_hand, abs=1e-12)


def test_log_rmse_by_hand():
    """Metric 3 of a constant table x2, with cos theta_i written from the protocol."""
    albedo = np.array([0.2, 0.1, 0.05])
    table = _constant_table(albedo)
    theta_h, theta_d, phi_d = cell_angles()
    # wi = the difference vector rotated by theta_h about y (phi_h = 0): its z.
    cos_i = -np.sin(theta_h) * np.sin(theta_d) * np.cos(phi_d) + np.cos(theta_h) * np.cos(theta_d)
    cos_i = np.clip(cos_i, 0.0, 1.0)[..., None]
    d = np.log(1 + 2 * albedo * cos_i) - np.log(1 + albedo * cos_i)
    assert metrics.log_rmse(table, 2 * table) == pytest.approx(math.sqrt(np.mean(d * d)), rel=1e-10)


def test_log_rmse_uses_reference_valid_cells_and_zero_for_missing(glossy):
    candidate = glossy.copy()
    valid = np.all(glossy >= 0, axis=-1)
    # Junk in the reference's missing cells must not matter.
    candidate[~valid] = 123.0
    assert metrics.log_rmse(glossy, candidate) == 0.0
    # A candidate missing value is read as 0.
    zeroed = glossy.copy()
    zeroed[10, 20, 30] = 0.0
    holed = glossy.copy()
    holed[10, 20, 30] = -1.0
    assert valid[10, 20, 30]
    assert metrics.log_rmse(glossy, holed) == metrics.log_rmse(glossy, zeroed) > 0


def test_swap_changes_psnrs_not_log_error(glossy):
    doubled = 2 * glossy
    doubled[glossy < 0] = -1.0
    forward = metrics.evaluate(glossy, doubled)
    backward = metrics.evaluate(doubled, glossy)
    assert forward["render_psnr"] != pytest.approx(backward["render_psnr"], abs=1e-3)
    assert forward["paper_psnr"] != pytest.approx(backward["paper_psnr"], abs=1e-3)
    assert forward["log_rmse"] == pytest.approx(backward["log_rmse"], rel=1e-12)


def test_evaluate_matches_the_separate_metrics(glossy):
    candidate = glossy * 1.1
    result = metrics.evaluate(glossy, candidate)
    assert set(result) == {"render_psnr", "paper_psnr", "log_rmse"}
    assert result["render_psnr"] == metrics.render_psnr(glossy, candidate)
    assert result["paper_psnr"] == metrics.paper_psnr(glossy, candidate)
    assert result["log_rmse"] == metrics.log_rmse(glossy, candidate)


def test_wrong_shape_is_refused():
    with pytest.raises(ValueError):
        metrics.render_all(np.zeros((90, 90, 90, 3)))


def test_reference_figures_dark_red_paint(merl_table):
    """EVALUATION.md: dark-red-paint against itself x2 (reference = the original).

    Uses the shipped material's table (written into the cache on first use).
    These figures pin the protocol's reading: the exposure is the 99th
    percentile over *all* sphere pixels, unlit ones included (lit pixels only
    would give 21.59 dB, the whole image with background 21.51 dB).
    """
    table = merl_table("dark-red-paint")
    result = metrics.evaluate(table, 2 * table)
    assert result["render_psnr"] == pytest.approx(21.50, abs=0.01)
    assert result["paper_psnr"] == pytest.approx(22.55, abs=0.01)
    assert result["log_rmse"] == pytest.approx(0.0750, abs=0.0001)
