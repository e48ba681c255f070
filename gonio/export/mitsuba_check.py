"""The bench row of the ``.bsdf`` export: write it, render it in Mitsuba, read it back (issue 14 (a), (d)).

``gonio bench export`` calls :func:`bsdf_check` once per material::

    from gonio.export.mitsuba_check import bsdf_check
    row = bsdf_check(material_table("merl/chrome-steel"), "work/", name="chrome-steel")
    row["render_psnr"], row["roundtrip_psnr"], row["reader_vs_mitsuba_psnr"]

Three numbers, because the format is not lossless for a MERL table: Metric 1
of Mitsuba's render against gonio's render of the table (target (a)); of the
re-imported table against the table (what a round trip loses); and of our
reader's render against Mitsuba's (the reader *is* the plugin, so a table
read back is what Mitsuba renders).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..reconstruction import metrics
from .mitsuba_bsdf import check_table, open_bsdf, read_bsdf, write_bsdf
from .mitsuba_render import load_bsdf, render_all_mitsuba, render_psnr_of_images, sphere_directions

__all__ = ["bsdf_check"]


def _reader_images(bsdf):
    """The three sphere images our reader makes of a loaded file (no Mitsuba): the plugin's render, in numpy."""
    images = []
    for light in range(3):
        pixels, view, light_dir = sphere_directions(light)
        image = np.zeros((256 * 256, 3))
        image[pixels] = bsdf.eval(view, light_dir)
        images.append(image.reshape(256, 256, 3))
    return images


def bsdf_check(table, workdir, *, name: str = "material", metadata: dict | None = None) -> dict:
    """One bench row for the ``.bsdf`` export of a table: write it, render it in Mitsuba, read it back.

    Targets (a) and (d) of issue 14: Mitsuba 3 loads the file and renders
    the protocol's sphere (Metric 1 against gonio's render of the table),
    and our reader re-imports it (Metric 1 of the re-imported table, and of
    our reader's own render against Mitsuba's, which shows the reader *is*
    the plugin).

    Parameters
    ----------
    table : array_like, shape (90, 90, 180, 3)
    workdir : str or os.PathLike
        Folder for the file (created if missing); the file is kept.
    name : str
        File stem (``NAME.bsdf``).
    metadata : dict, optional
        Provenance stored in the file.

    Returns
    -------
    dict
        ``file``, ``bytes``; ``render_psnr`` (Mitsuba vs gonio, mean over
        the lights, dB) and ``render_psnr_per_light``; ``roundtrip_psnr``
        (the re-imported table vs the table) and its per-light list;
        ``reader_vs_mitsuba_psnr`` (our reader's render vs Mitsuba's);
        ``seconds_write``, ``seconds_mitsuba`` (load and three renders),
        ``seconds_read`` and ``seconds`` in all.
    """
    start = time.perf_counter()
    folder = Path(workdir)
    folder.mkdir(parents=True, exist_ok=True)
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)) or "material"
    path = folder / f"{safe}.bsdf"
    table = check_table(table)
    write_bsdf(table, path, metadata=metadata)
    written = time.perf_counter()
    images = render_all_mitsuba(load_bsdf({"type": "measured", "filename": str(path)}))
    rendered = time.perf_counter()
    reference = metrics.render_all(table)
    per_light = render_psnr_of_images(reference, images)
    back = read_bsdf(path)
    read = time.perf_counter()
    roundtrip = render_psnr_of_images(reference, metrics.render_all(back))
    reader = render_psnr_of_images(images, _reader_images(open_bsdf(path)))
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "render_psnr": float(np.mean(per_light)),
        "render_psnr_per_light": [float(v) for v in per_light],
        "roundtrip_psnr": float(np.mean(roundtrip)),
        "roundtrip_psnr_per_light": [float(v) for v in roundtrip],
        "reader_vs_mitsuba_psnr": float(np.mean(reader)),
        "seconds_write": written - start,
        "seconds_mitsuba": rendered - written,
        "seconds_read": read - rendered,
        "seconds": time.perf_counter() - start,
    }
