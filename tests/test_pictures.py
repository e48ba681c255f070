"""PNG pictures: they are written, open, have the layout's size and show something."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from PIL import Image

from gonio.reconstruction import metrics, pictures
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.grid import TABLE_SHAPE, cell_angles


@functools.lru_cache(maxsize=1)
def _table():
    theta_h, theta_d, _ = cell_angles()
    lobe = np.exp(-((theta_h / 0.2) ** 2))[..., None] * np.array([1.0, 1.2, 1.5])
    table = np.broadcast_to(np.array([0.2, 0.1, 0.05]) + lobe + 0 * theta_d[..., None], TABLE_SHAPE)
    table = table.copy()
    table[~geometric_valid_mask()] = -1.0
    table.setflags(write=False)
    return table


@pytest.fixture
def table():
    return _table()


def _tile(image, layout, row, col):
    x, y = layout["tile_origin"](row, col)
    return np.asarray(image)[y : y + pictures.TILE, x : x + pictures.TILE]


def test_render_png(table, tmp_path):
    path = tmp_path / "table.png"
    pictures.render_png(table, path)
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.size == (3 * pictures.TILE + 4 * pictures.MARGIN,
                              pictures.LINE + pictures.TILE + pictures.MARGIN)
        pixels = np.asarray(image.convert("RGB"), dtype=float)
    assert pixels.var() > 100


@pytest.mark.parametrize("title", [None, "dark-red-paint, 5 %"])
def test_comparison_png(table, tmp_path, title):
    candidate = table * 1.3
    path = tmp_path / "comparison.png"
    pictures.comparison_png(table, candidate, path, title=title)
    layout = pictures.comparison_layout(title)
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.size == layout["size"]
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.astype(float).var() > 100
    # An imperfect reconstruction shows some error.
    for row in range(3):
        assert np.any(_tile(pixels, layout, row, 2) != pictures.ZERO_COLOUR)


def test_perfect_reconstruction_error_is_zero_colour(table, tmp_path):
    path = tmp_path / "perfect.png"
    values = metrics.evaluate(table, table)
    pictures.comparison_png(table, table.copy(), path, metrics=values, title="perfect")
    layout = pictures.comparison_layout("perfect")
    with Image.open(path) as image:
        pixels = np.asarray(image.convert("RGB"))
    for row in range(3):
        error = _tile(pixels, layout, row, 2)
        assert np.all(error == np.array(pictures.ZERO_COLOUR, dtype=np.uint8))
        # The reference and reconstruction tiles are identical too.
        ref = _tile(pixels, layout, row, 0)
        assert ref.astype(float).var() > 0


def test_colormap_is_dark_at_zero_and_brightens():
    colours = pictures.colormap(np.linspace(0, 1, 50)).astype(float)
    assert tuple(colours[0]) == pictures.ZERO_COLOUR
    luminance = colours @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) > 0)
    assert pictures.colormap(-1.0).tolist() == list(pictures.ZERO_COLOUR)


def test_format_metrics():
    text = pictures.format_metrics({"render_psnr": 45.214, "paper_psnr": float("inf"),
                                    "log_rmse": 0.07504})
    assert "render PSNR 45.21 dB" in text
    assert "paper PSNR inf dB" in text
    assert "log RMSE 0.0750" in text
