"""PNG pictures of tables and of reconstructions against their reference.

The renders are the evaluation protocol's three spheres
(:mod:`gonio.reconstruction.metrics`), so a picture shows exactly what the
metrics measure.  Pillow only (no matplotlib): the project depends on Pillow
anyway and the pictures must be producible on a headless acquisition PC.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from . import metrics as _m

#: Side of one sphere tile, in pixels (the protocol's image size).
TILE = _m.IMAGE_SIZE
#: Gap between tiles and around the picture.
MARGIN = 8
#: Height of one line of text (labels, titles).
LINE = 22
#: Width of the row-label column ("L1", ...) in comparison pictures.
ROW_LABEL_WIDTH = 32
#: Width of the colour bar and of the space for its tick labels.
BAR_WIDTH = 16
BAR_LABEL_WIDTH = 56

BACKGROUND = (255, 255, 255)
TEXT = (0, 0, 0)

# An approximation of matplotlib's 'magma' (perceptually uniform, dark at
# zero so that a perfect reconstruction is a black error map, and readable
# in grey-scale print): its values at nine evenly spaced points, linearly
# interpolated between them.
_MAGMA_POINTS = np.array(
    [
        (0, 0, 4),
        (28, 16, 68),
        (79, 18, 123),
        (129, 37, 129),
        (181, 54, 122),
        (229, 80, 100),
        (251, 135, 97),
        (254, 194, 135),
        (252, 253, 191),
    ],
    dtype=float,
)
_MAGMA_POSITIONS = np.linspace(0.0, 1.0, len(_MAGMA_POINTS))

#: The colour of zero error.
ZERO_COLOUR = tuple(int(c) for c in _MAGMA_POINTS[0])


def colormap(values) -> np.ndarray:
    """RGB ``uint8`` colours (..., 3) of values in ``[0, 1]`` (clipped) by the magma approximation."""
    v = np.clip(np.asarray(values, dtype=float), 0.0, 1.0)
    channels = [np.interp(v, _MAGMA_POSITIONS, _MAGMA_POINTS[:, c]) for c in range(3)]
    return np.round(np.stack(channels, axis=-1)).astype(np.uint8)


def _font(size: int):
    """Pillow's default font at ``size`` where the Pillow build allows, else its bitmap font."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, ImportError, AttributeError):  # Pillow < 10.1 or no FreeType
        return ImageFont.load_default()


def _to_uint8(display) -> np.ndarray:
    return np.round(255.0 * np.clip(display, 0.0, 1.0)).astype(np.uint8)


def _format_db(value: float) -> str:
    return "inf dB" if math.isinf(value) else f"{value:.2f} dB"


def format_metrics(values: dict) -> str:
    """One line of the three figures, e.g. ``render PSNR 45.21 dB  paper PSNR ...``."""
    return (
        f"render PSNR {_format_db(values['render_psnr'])}   "
        f"paper PSNR {_format_db(values['paper_psnr'])}   "
        f"log RMSE {values['log_rmse']:.4f}"
    )


def render_png(table, path) -> Image.Image:
    """Save the three protocol renders of a table side by side, labelled L1, L2, L3.

    Each image is tone mapped with its own exposure (there is no reference
    here), so each shows its full range.

    Parameters
    ----------
    table : array_like, shape (90, 90, 180, 3)
    path : str or Path
        PNG file to write.

    Returns
    -------
    PIL.Image.Image
        The picture, ``(3 * TILE + 4 * MARGIN) x (LINE + TILE + MARGIN)``.
    """
    images = _m.render_all(table)
    width = 3 * TILE + 4 * MARGIN
    height = LINE + TILE + MARGIN
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    font = _font(16)
    for index, image in enumerate(images):
        e = _m.exposure(image)
        display = _m.tone_map(image, e) if e > 0 else np.zeros_like(image)
        x = MARGIN + index * (TILE + MARGIN)
        canvas.paste(Image.fromarray(_to_uint8(display)), (x, LINE))
        draw.text((x + TILE // 2, LINE // 2), f"L{index + 1}", fill=TEXT, font=font, anchor="mm")
    canvas.save(Path(path), format="PNG")
    return canvas


def comparison_layout(title: str | None = None) -> dict:
    """Geometry of a :func:`comparison_png` picture, for callers and tests.

    Returns
    -------
    dict
        ``size`` (width, height), ``tile_origin(row, col)`` a function giving
        the top-left pixel of the tile of light ``row`` (0..2) and column
        ``col`` (0 reference, 1 reconstruction, 2 error), and ``bar`` the box
        ``(left, top, right, bottom)`` of the colour bar.
    """
    header_lines = 2 + (1 if title else 0)  # [title], metrics, column headers
    top = MARGIN + header_lines * LINE
    left = ROW_LABEL_WIDTH

    def tile_origin(row: int, col: int) -> tuple[int, int]:
        return left + col * (TILE + MARGIN), top + row * (TILE + MARGIN)

    bar_left = left + 3 * (TILE + MARGIN)
    bar = (bar_left, top, bar_left + BAR_WIDTH, top + 3 * TILE + 2 * MARGIN)
    width = bar[2] + BAR_LABEL_WIDTH
    height = top + 3 * (TILE + MARGIN)
    return {"size": (width, height), "tile_origin": tile_origin, "bar": bar, "top": top}


def comparison_png(reference, candidate, path, metrics=None, title=None) -> Image.Image:
    """Save a reference/reconstruction/error grid with the protocol's figures on it.

    One row per light; columns are the reference render, the reconstruction
    render and a heat map of ``|t(ref) - t(cand)|`` averaged over channels.
    Both renders are tone mapped with the *reference's* exposure, as the
    metrics are, so that what looks different is what is measured.  The
    heat map's scale runs from 0 to the largest error in the picture (a fixed
    0..1 scale would show good reconstructions as uniformly black); a colour
    bar gives the scale.  The three metrics are printed at the top and each
    row's render PSNR on its reconstruction tile.

    Parameters
    ----------
    reference, candidate : array_like, shape (90, 90, 180, 3)
    path : str or Path
        PNG file to write.
    metrics : dict, optional
        The output of :func:`gonio.reconstruction.metrics.evaluate`, when
        already computed; computed here otherwise.
    title : str, optional
        A first line (e.g. material, method and sampling rate).

    Returns
    -------
    PIL.Image.Image
        The picture; its geometry is :func:`comparison_layout` ``(title)``.
    """
    ref_images = _m.render_all(reference)
    cand_images = _m.render_all(candidate)
    values = metrics if metrics is not None else {
        "render_psnr": _m._render_psnr_images(ref_images, cand_images),
        "paper_psnr": _m._paper_psnr_images(ref_images, cand_images),
        "log_rmse": _m.log_rmse(reference, candidate),
    }
    per_image = _m._render_psnr_list(ref_images, cand_images)

    displays, errors = [], []
    for ref, cand in zip(ref_images, cand_images):
        e = _m.exposure(ref)
        if e > 0:
            t_ref, t_cand = _m.tone_map(ref, e), _m.tone_map(cand, e)
        else:  # black reference: nothing to expose by; show black
            t_ref = t_cand = np.zeros_like(ref)
        displays.append((t_ref, t_cand))
        errors.append(np.mean(np.abs(t_ref - t_cand), axis=-1))
    vmax = max(float(err.max()) for err in errors)
    scale = vmax if vmax > 0 else 1.0

    layout = comparison_layout(title)
    canvas = Image.new("RGB", layout["size"], BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    font = _font(14)
    small = _font(12)

    y = MARGIN
    if title:
        draw.text((MARGIN, y), str(title), fill=TEXT, font=_font(16))
        y += LINE
    draw.text((MARGIN, y), format_metrics(values), fill=TEXT, font=font)
    y += LINE
    for col, label in enumerate(("reference", "reconstruction", "|error| (display units)")):
        x, _ = layout["tile_origin"](0, col)
        draw.text((x + TILE // 2, y + LINE // 2), label, fill=TEXT, font=font, anchor="mm")

    for row in range(3):
        t_ref, t_cand = displays[row]
        tiles = (
            _to_uint8(t_ref),
            _to_uint8(t_cand),
            colormap(errors[row] / scale),
        )
        for col, tile in enumerate(tiles):
            canvas.paste(Image.fromarray(tile), layout["tile_origin"](row, col))
        x0, y0 = layout["tile_origin"](row, 0)
        draw.text((ROW_LABEL_WIDTH // 2, y0 + TILE // 2), f"L{row + 1}", fill=TEXT, font=font,
                  anchor="mm")
        x1, y1 = layout["tile_origin"](row, 1)
        label = f"PSNR {_format_db(per_image[row])}"
        box = draw.textbbox((x1 + 4, y1 + 4), label, font=small)
        draw.rectangle((box[0] - 2, box[1] - 2, box[2] + 2, box[3] + 2), fill=(0, 0, 0))
        draw.text((x1 + 4, y1 + 4), label, fill=(255, 255, 255), font=small)

    # Colour bar: top is the largest error, bottom zero.
    left, top, right, bottom = layout["bar"]
    ramp = np.linspace(1.0, 0.0, bottom - top)
    bar = np.repeat(colormap(ramp)[:, None, :], right - left, axis=1)
    canvas.paste(Image.fromarray(bar), (left, top))
    draw.rectangle((left, top, right - 1, bottom - 1), outline=TEXT)
    for fraction in (0.0, 0.5, 1.0):
        ty = bottom - 1 - fraction * (bottom - top - 1)
        draw.line((right, ty, right + 3, ty), fill=TEXT)
        anchor = "ls" if fraction == 0.0 else ("la" if fraction == 1.0 else "lm")
        draw.text((right + 5, ty), f"{fraction * scale:.3g}", fill=TEXT, font=small, anchor=anchor)

    canvas.save(Path(path), format="PNG")
    return canvas
