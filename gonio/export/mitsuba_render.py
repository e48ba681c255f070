"""The EVALUATION.md sphere rendered by Mitsuba 3, pixel for pixel comparable with gonio's.

An exported material is only as good as what a renderer makes of it, so the
exports are judged by rendering them in Mitsuba 3 (``scalar_rgb``) and
comparing with :func:`gonio.reconstruction.metrics.render_sphere` of the table
they came from, with Metric 1 (:func:`mitsuba_render_psnr`).

How the image is made, and why this way.  The protocol's image is a direct
lighting render: each sphere pixel is ``rho(L, v) * max(0, n . L)`` at the
pixel *centre*, one directional light, no shadows (a convex sphere cannot
shadow itself) and no interreflection.  That is exactly what a Mitsuba BSDF's
``eval(ctx, si, wo)`` returns (Mitsuba's ``eval`` includes the cosine of
``wo``), so :func:`render_sphere_mitsuba` calls the loaded plugin's ``eval``
once per lit pixel, with ``si.wi`` the view and ``wo`` the light in the same
local frame :func:`~gonio.reconstruction.metrics.sphere_geometry` uses.  A
scene render (sphere, orthographic sensor, directional emitter) would compute
the same integrand, but its pixel filter averages over the pixel footprint
and its sampler adds noise, so it could never match the protocol pixel for
pixel; evaluating the plugin keeps every difference in the image the BSDF's
own.  The exposure and tone map are the protocol's (the reference render's
99th percentile, gamma 2.2), applied by :func:`render_psnr_of_images`.

Usage::

    from gonio.export.mitsuba_render import mitsuba_render_psnr
    db = mitsuba_render_psnr(table, {"type": "measured", "filename": "paint.bsdf"})
    db = mitsuba_render_psnr(table, {"type": "principled", "base_color": {"type": "rgb", "value": [.5, .1, .1]}})

Mitsuba is an optional extra: it is imported on first use, and its absence is
a :class:`MitsubaUnavailableError` that names ``pip install gonio[mitsuba]``.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..errors import GonioError, one_line
from ..reconstruction import metrics
from .tensor_file import TensorFileError, read_tensor_file

__all__ = [
    "MITSUBA_VARIANT",
    "MitsubaUnavailableError",
    "MitsubaLoadError",
    "load_mitsuba",
    "load_bsdf",
    "sphere_directions",
    "render_sphere_mitsuba",
    "render_all_mitsuba",
    "render_psnr_of_images",
    "mitsuba_render_psnr",
    "mitsuba_per_image_psnr",
]

#: The Mitsuba variant every render uses: RGB, so that the three channels are
#: the table's three, and scalar, so that no JIT compiler is needed.
MITSUBA_VARIANT = "scalar_rgb"


class MitsubaUnavailableError(GonioError, RuntimeError):
    """Mitsuba 3 (or its ``scalar_rgb`` variant) is not installed; the message says how to get it."""


class MitsubaLoadError(GonioError, ValueError):
    """Mitsuba refused a BSDF description or file; the message carries Mitsuba's reason."""


def load_mitsuba():
    """The ``mitsuba`` module with the :data:`MITSUBA_VARIANT` variant set.

    Imported here, not at module level, so that ``import gonio`` and every
    core command work without the extra.

    Raises
    ------
    MitsubaUnavailableError
        Mitsuba is not installed, or was built without ``scalar_rgb``.
    """
    try:
        import mitsuba as mi
    except ImportError as error:
        raise MitsubaUnavailableError(
            f"Mitsuba 3 is needed to render exported materials but cannot be imported ({error}); "
            "install it with: pip install gonio[mitsuba]"
        ) from None
    if mi.variant() != MITSUBA_VARIANT:
        if MITSUBA_VARIANT not in mi.variants():
            raise MitsubaUnavailableError(
                f"this Mitsuba build has no {MITSUBA_VARIANT!r} variant (it has {', '.join(mi.variants())}); "
                "install the release build with: pip install gonio[mitsuba]"
            )
        mi.set_variant(MITSUBA_VARIANT)
    return mi


def _check_tensor_file(filename):
    """Refuse a truncated or garbled ``.bsdf`` before Mitsuba maps it.

    Mitsuba memory-maps a tensor file and does not check that each field's
    data lies inside it, so a truncated file is read out of bounds (garbage
    or a crash) instead of refused.  A name that is not a file here is left
    to Mitsuba's file resolver and its own error.
    """
    if os.path.isfile(filename):
        try:
            read_tensor_file(filename)
        except TensorFileError as error:
            raise MitsubaLoadError(f"Mitsuba's measured plugin cannot use {error}") from None


def load_bsdf(bsdf):
    """A loaded Mitsuba BSDF from a plugin dict (``{"type": "measured", "filename": ...}``).

    An already loaded ``mitsuba.BSDF`` is returned as it is, so that a caller
    rendering several images loads (and parses a ``.bsdf`` file) once.

    Raises
    ------
    MitsubaLoadError
        ``bsdf`` is not a dict with a ``"type"``, or Mitsuba cannot load it
        (unknown plugin, missing or malformed file, bad parameter).
    """
    mi = load_mitsuba()
    if isinstance(bsdf, mi.BSDF):
        return bsdf
    if not isinstance(bsdf, dict) or "type" not in bsdf:
        raise MitsubaLoadError(
            f"a Mitsuba BSDF must be given as a plugin dict with a 'type' (e.g. {{'type': 'measured', "
            f"'filename': 'x.bsdf'}}), got {bsdf!r:.200}"
        )
    if bsdf["type"] == "measured" and isinstance(bsdf.get("filename"), (str, os.PathLike)):
        _check_tensor_file(bsdf["filename"])
    try:
        loaded = mi.load_dict(dict(bsdf))
    except Exception as error:  # Mitsuba raises RuntimeError/TypeError/ValueError with its reason
        raise MitsubaLoadError(f"Mitsuba could not load the BSDF {bsdf!r:.300}: {one_line(error, 1000)}") from None
    if not isinstance(loaded, mi.BSDF):
        raise MitsubaLoadError(f"{bsdf!r:.300} is a Mitsuba {type(loaded).__name__}, not a BSDF")
    return loaded


def sphere_directions(light_index: int):
    """The lit pixels of light ``light_index`` and their view and light directions in local frames.

    Returns ``(pixels, view, light)``: flat pixel indices (C order over
    256 x 256) and two (n, 3) arrays of unit vectors, normal +z.  What a
    BSDF is evaluated at to make :func:`render_sphere_mitsuba`'s image (our
    reader of ``.bsdf`` files renders through it without Mitsuba).

    The frame is the one :func:`metrics.sphere_geometry` reads the table in
    (``t = normalize(x x n)``, ``b = n x t``), so that even an anisotropic
    BSDF would be evaluated alike.
    """
    light_index = _check_light(light_index)
    geom = metrics.sphere_geometry()
    pixels = geom.lit_pixels[light_index]
    n = geom.normals.reshape(-1, 3)[pixels]
    t, b = metrics._tangent_frame(n)
    view = np.array([0.0, 0.0, 1.0])
    light = np.asarray(metrics.LIGHTS[light_index])
    wi = np.stack([t @ view, b @ view, n @ view], axis=-1)
    wo = np.stack([t @ light, b @ light, n @ light], axis=-1)
    return pixels, wi, wo


def _check_light(light_index):
    if isinstance(light_index, bool) or not isinstance(light_index, (int, np.integer)) or not (
        0 <= light_index < len(metrics.LIGHTS)
    ):
        raise ValueError(f"light_index must be 0, 1 or 2 (L1, L2, L3), got {light_index!r}")
    return int(light_index)


def render_sphere_mitsuba(bsdf, light_index: int) -> np.ndarray:
    """Linear render of the protocol's sphere under light ``light_index`` by Mitsuba's BSDF.

    Pixel for pixel the image :func:`metrics.render_sphere` makes of a table,
    with the BSDF in place of the table's nearest-cell lookup: each lit
    pixel is the plugin's ``eval`` (BSDF times ``n . L``) with ``si.wi`` the
    view and ``wo`` the light; zero off the sphere and where ``n . L <= 0``.

    Parameters
    ----------
    bsdf : dict or mitsuba.BSDF
        A Mitsuba plugin dict (``{"type": "measured", "filename": ...}``,
        ``{"type": "principled", ...}``, any BSDF) or a loaded BSDF.
    light_index : int
        0, 1 or 2 for L1, L2, L3 of ``EVALUATION.md``.

    Returns
    -------
    ndarray, shape (256, 256, 3)
    """
    light_index = _check_light(light_index)
    mi = load_mitsuba()
    plugin = load_bsdf(bsdf)
    pixels, wi, wo = sphere_directions(light_index)
    ctx = mi.BSDFContext()
    si = mi.SurfaceInteraction3f()
    vector = mi.Vector3f
    values = np.empty((len(pixels), 3))
    for k, (view, light) in enumerate(zip(wi.tolist(), wo.tolist())):
        si.wi = vector(*view)
        values[k] = plugin.eval(ctx, si, vector(*light))
    image = np.zeros((metrics.IMAGE_SIZE * metrics.IMAGE_SIZE, 3))
    image[pixels] = values
    return image.reshape(metrics.IMAGE_SIZE, metrics.IMAGE_SIZE, 3)


def render_all_mitsuba(bsdf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three linear renders (L1, L2, L3) of a Mitsuba BSDF; see :func:`render_sphere_mitsuba`.

    The BSDF is loaded once for the three.
    """
    plugin = load_bsdf(bsdf)
    return tuple(render_sphere_mitsuba(plugin, index) for index in range(len(metrics.LIGHTS)))


def render_psnr_of_images(reference_images, candidate_images) -> list[float]:
    """Metric 1 of each image pair (dB): tone-mapped PSNR over sphere pixels, reference exposure.

    The protocol's computation (:func:`metrics.render_psnr`) on images
    rather than tables, so that a Mitsuba render can be the candidate.
    """
    mask = metrics.sphere_geometry().mask
    values = []
    for ref, cand in zip(reference_images, candidate_images):
        e = metrics.exposure(ref)
        diff = metrics.tone_map(ref[mask], e) - metrics.tone_map(np.asarray(cand)[mask], e)
        mse = float(np.mean(diff * diff))
        values.append(math.inf if mse == 0.0 else 10.0 * math.log10(1.0 / mse))
    return values


def mitsuba_per_image_psnr(reference_table, bsdf) -> list[float]:
    """Metric 1 of Mitsuba's render of ``bsdf`` against gonio's of ``reference_table``, per light (dB).

    Says under which light (L3 is the grazing one) an export loses.
    """
    return render_psnr_of_images(metrics.render_all(reference_table), render_all_mitsuba(bsdf))


def mitsuba_render_psnr(reference_table, bsdf) -> float:
    """Metric 1 (mean over the three lights, dB) of Mitsuba's render of ``bsdf`` against the table's.

    Parameters
    ----------
    reference_table : array_like, shape (90, 90, 180, 3)
        The table the export came from (or the table of the analytic
        model's parameters); its gonio render is the reference and sets the
        exposure.
    bsdf : dict or mitsuba.BSDF
        What Mitsuba renders.

    Returns
    -------
    float
        dB; ``inf`` when the images agree exactly.
    """
    return float(np.mean(mitsuba_per_image_psnr(reference_table, bsdf)))
