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


def test_light_index_and_bad_bsdf_are_clear_errors():
    with pytest.raises(ValueError, match="light_index"):
        render_sphere_mitsuba(_diffuse_bsdf(), 3)
    with pytest.raises(MitsubaLoadError, match="plugin dict"):
        render_sphere_mitsuba("diffuse", 0)
    with pytest.raises(MitsubaLoadError, match="no-such-plugin"):
        render_sphere_mitsuba({"type": "no-such-plugin"}, 0)
    with pytest.raises(GonioError, match="could not load"):
        render_sphere_mitsuba({"type": "measured", "filename": "/nonexistent/x.bsdf"}, 0)
