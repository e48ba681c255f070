"""Fitted parameters as a Mitsuba 3 ``principled`` BSDF: a plugin dict, an XML fragment, and the render check.

The principled model of :mod:`gonio.export.analytic` is Mitsuba 3's
``principled`` plugin term by term, so the fitted numbers go into the plugin
unchanged (``base_color`` as linear RGB; ``specular`` rather than ``eta``:
the plugin takes one or the other).  The ``ggx`` model (glTF's BRDF) has no
exact Mitsuba plugin; its parameters are written as ``principled`` too, the
nearest Mitsuba has (Burley rather than Lambert diffuse, separable rather
than height-correlated Smith): say so when you ship one.

:func:`write_mitsuba_scene` writes a fragment ``mi.load_string`` loads::

    <bsdf type="principled" version="3.0.0" id="gonio-material">
        <rgb name="base_color" value="0.25, 0.034, 0.013"/>
        <float name="metallic" value="0.04"/>
        ...
    </bsdf>

The provenance record goes into an XML comment above it as JSON: Mitsuba's
scene format has no metadata element, and a comment is what survives a
``<include>`` into a user's scene.

:func:`render_check` is target (b)'s second half: Mitsuba's render of the
parameters against gonio's render of :func:`~gonio.export.analytic.model_table`
of the same parameters.
"""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..files import write_atomic
from .analytic import FitError, MaterialParams, model_table

__all__ = ["mitsuba_bsdf_dict", "mitsuba_scene_xml", "render_check", "write_mitsuba_scene"]

#: The scene format version the fragment declares (Mitsuba 3's).
SCENE_VERSION = "3.0.0"

_FLOATS = ("metallic", "roughness", "specular", "sheen", "clearcoat", "clearcoat_gloss")


def _check_params(params):
    if not isinstance(params, MaterialParams):
        raise FitError(f"expected MaterialParams (from gonio.export.analytic), got {type(params).__name__}")
    return params


def mitsuba_bsdf_dict(params: MaterialParams) -> dict:
    """The Mitsuba 3 plugin dict of the parameters: ``{"type": "principled", "base_color": {...}, ...}``.

    Zero-valued lobes (sheen, clearcoat) are left out: the plugin then skips
    them, which gives the same values.
    """
    params = _check_params(params)
    bsdf = {"type": "principled", "base_color": {"type": "rgb", "value": list(params.base_color)}}
    for name in _FLOATS:
        value = getattr(params, name)
        if (name == "sheen" and not value) or (name.startswith("clearcoat") and not params.clearcoat):
            continue
        bsdf[name] = value
    return bsdf


def _comment(provenance) -> str:
    text = json.dumps(provenance, indent=1, sort_keys=True, default=str)
    # "--" may not appear inside an XML comment; JSON never needs it outside strings.
    return "<!-- gonio provenance (JSON):\n" + text.replace("--", "- -") + "\n-->\n"


def mitsuba_scene_xml(params: MaterialParams, provenance: dict | None = None, *,
                      bsdf_id: str = "gonio-material") -> str:
    """The ``<bsdf type="principled">`` fragment as text (see :func:`write_mitsuba_scene`)."""
    bsdf = mitsuba_bsdf_dict(params)
    lines = ['<?xml version="1.0" encoding="utf-8"?>']
    note = (f"fitted {params.model} model" + ("" if params.model == "principled" else
            " (glTF metallic-roughness), written as Mitsuba's nearest plugin, principled"))
    lines.append(f"<!-- {note}; base_color is linear RGB -->")
    if provenance is not None:
        lines.append(_comment(provenance).rstrip("\n"))
    lines.append(f'<bsdf type="principled" version="{SCENE_VERSION}" id={quoteattr(bsdf_id)}>')
    color = ", ".join(f"{c:.9g}" for c in bsdf["base_color"]["value"])
    lines.append(f'    <rgb name="base_color" value="{color}"/>')
    for name in _FLOATS:
        if name in bsdf:
            lines.append(f'    <float name="{name}" value="{bsdf[name]:.9g}"/>')
    lines.append("</bsdf>")
    return "\n".join(lines) + "\n"


def write_mitsuba_scene(params: MaterialParams, path, provenance: dict | None = None) -> None:
    """Write the Mitsuba 3 XML fragment of the parameters to ``path`` (atomically).

    Load it with ``mi.load_file(path)`` or ``mi.load_string(text)``, or
    paste the ``<bsdf>`` into a scene.  ``provenance`` (a JSON-able dict)
    goes into a comment above the element.
    """
    write_atomic(Path(path), mitsuba_scene_xml(params, provenance))


def render_direct(params: MaterialParams) -> tuple:
    """gonio's own render of the parameters: the model evaluated at each lit pixel's exact directions.

    The same image :func:`gonio.reconstruction.metrics.render_sphere` makes
    of a table, with :func:`~gonio.export.analytic.model_brdf` in place of
    the table's nearest-cell lookup (and of Mitsuba's ``eval`` in
    :func:`gonio.export.mitsuba_render.render_sphere_mitsuba`).  Needs no
    Mitsuba.
    """
    from ..reconstruction import metrics
    from .analytic import model_brdf
    from .mitsuba_render import sphere_directions

    params = _check_params(params)
    images = []
    for light in range(len(metrics.LIGHTS)):
        pixels, view, light_dir = sphere_directions(light)
        image = np.zeros((metrics.IMAGE_SIZE * metrics.IMAGE_SIZE, 3))
        image[pixels] = model_brdf(params, light_dir, view) * light_dir[:, 2:3]
        images.append(image.reshape(metrics.IMAGE_SIZE, metrics.IMAGE_SIZE, 3))
    return tuple(images)


def render_check(params: MaterialParams, reference_table=None) -> dict:
    """Do Mitsuba and gonio agree on what the parameters mean?  Target (b)'s second half.

    Renders the parameters with Mitsuba's ``principled`` plugin
    (:func:`gonio.export.mitsuba_render.render_all_mitsuba`) and compares
    with gonio's two renders of the same parameters: :func:`render_direct`
    (the model at the pixels' exact directions) and the protocol render of
    :func:`model_table` (the model sampled on the MERL grid, read through the
    nearest cell, as every table is rendered):

    ``mitsuba_vs_direct_psnr``, ``mitsuba_vs_model_psnr``
        Metric 1 of Mitsuba's images against gonio's direct render and
        against the model table's render (gonio's image is the reference).
        The first is the parameters' meaning alone; the second adds the
        grid (a table holds each cell's value at its lower corner).
    ``model_vs_table_psnr``, ``direct_vs_table_psnr``, ``mitsuba_vs_table_psnr``
        With a ``reference_table`` (the measured table the parameters were
        fitted to): Metric 1 against it of the model table's render, of
        gonio's direct render and of Mitsuba's render;
        ``difference_db`` = Mitsuba minus gonio's direct render (the
        target's figure) and ``table_difference_db`` = Mitsuba minus the
        model table's render.
    """
    from ..reconstruction import metrics
    from .mitsuba_render import load_bsdf, render_all_mitsuba, render_psnr_of_images

    def psnr(reference, candidate):
        return float(np.mean(render_psnr_of_images(reference, candidate)))

    params = _check_params(params)
    plugin = load_bsdf(mitsuba_bsdf_dict(params))
    mitsuba_images = render_all_mitsuba(plugin)
    direct_images = render_direct(params)
    model_images = metrics.render_all(model_table(params))
    out = {"mitsuba_vs_direct_psnr": psnr(direct_images, mitsuba_images),
           "mitsuba_vs_model_psnr": psnr(model_images, mitsuba_images)}
    if reference_table is not None:
        table_images = metrics.render_all(reference_table)
        model, direct, mitsuba = (psnr(table_images, images) for images in (model_images, direct_images,
                                                                             mitsuba_images))
        out.update(model_vs_table_psnr=model, direct_vs_table_psnr=direct, mitsuba_vs_table_psnr=mitsuba,
                   difference_db=mitsuba - direct, table_difference_db=mitsuba - model)
    return out
