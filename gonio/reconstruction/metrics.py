"""The evaluation protocol of ``EVALUATION.md``: three sphere renders and three metrics.

Every number the project reports about a reconstruction (README, benchmarks,
issues) comes from here, so that they all mean the same thing:

* Metric 1, :func:`render_psnr` -- the headline: PSNR of tone-mapped renders
  over sphere pixels, in floating point.
* Metric 2, :func:`paper_psnr` -- the seed paper's style: 8-bit renders,
  peak 255, background included; only for comparison with published tables.
* Metric 3, :func:`log_rmse` -- cosine-weighted log error in BRDF space over
  the reference's valid cells.

Tables are arrays of shape ``(90, 90, 180, 3)`` indexed
``(theta_h, theta_d, phi_d, channel)`` in reflectance units, missing cells
negative.  Renders read them through the official MERL reader's nearest
lookup (:func:`gonio.reconstruction.geometry.cell_of_directions`); the cell
each sphere pixel reads is fixed by the geometry alone, so it is computed
once (:func:`sphere_geometry`) and a render is only a gather and a multiply.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .geometry import cell_of_directions, incoming_cosine, valid_mask
from .grid import TABLE_SHAPE

#: Image side in pixels.
IMAGE_SIZE = 256

#: The three directional lights of the protocol, normalised.  L3 comes from
#: behind the sphere (negative z) and only lights a grazing crescent: it
#: tests grazing angles and Fresnel.
LIGHTS = tuple(
    tuple(np.asarray(light, dtype=float) / np.linalg.norm(light))
    for light in ((1.0, 1.0, 2.0), (-1.0, 0.2, 0.3), (0.0, 0.6, -0.8))
)

#: Display gamma of the tone map.
GAMMA = 2.2

#: Percentile of the reference's sphere pixel values that maps to white.
EXPOSURE_PERCENTILE = 99.0


class SphereGeometry:
    """Fixed geometry of the three renders (see :func:`sphere_geometry`).

    Attributes
    ----------
    mask : ndarray of bool, shape (256, 256)
        Pixels on the sphere, ``x**2 + y**2 < 1``.
    normals : ndarray, shape (256, 256, 3)
        Unit normal of every sphere pixel (zero off the sphere).
    lit_pixels : tuple of ndarray of intp
        Per light, flat pixel indices (C order over 256 x 256) of the sphere
        pixels with ``n . L > 0``.
    cells : tuple of ndarray of intp
        Per light, the flat cell index (C order over the grid) each lit pixel
        reads, by the official reader's nearest lookup.
    cosines : tuple of ndarray
        Per light, ``n . L`` at each lit pixel.
    """

    def __init__(self, mask, normals, lit_pixels, cells, cosines):
        self.mask = mask
        self.normals = normals
        self.lit_pixels = lit_pixels
        self.cells = cells
        self.cosines = cosines


def _tangent_frame(n):
    """An orthonormal tangent frame ``(t, b)`` at unit normals ``n`` (..., 3).

    Any frame will do for an isotropic table (only the angles between
    ``n``, ``L`` and ``v`` matter); this one is ``t = normalize(a x n)`` with
    ``a`` the world x axis, which is never parallel to a sphere normal facing
    the camera, and ``b = n x t``.
    """
    a = np.zeros_like(n)
    a[..., 0] = 1.0
    t = np.cross(a, n)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    b = np.cross(n, t)
    return t, b


@functools.lru_cache(maxsize=1)
def sphere_geometry() -> SphereGeometry:
    """Pixel mask, normals and, per light, the cells and cosines the renders read.

    Cached because the geometry never changes: computing the lookups costs
    about as much as a hundred renders, and the benchmarks render thousands
    of tables.  The returned arrays are made read-only so that the cache
    cannot be corrupted by a caller.

    Returns
    -------
    SphereGeometry
    """
    centres = -1.0 + (np.arange(IMAGE_SIZE) + 0.5) * (2.0 / IMAGE_SIZE)
    x = centres[None, :]  # column j
    y = centres[::-1][:, None]  # row i: y = 1 - (i + 0.5) * 2/256
    x, y = np.broadcast_arrays(x, y)
    r2 = x * x + y * y
    mask = r2 < 1.0
    normals = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3))
    normals[..., 0] = np.where(mask, x, 0.0)
    normals[..., 1] = np.where(mask, y, 0.0)
    normals[..., 2] = np.where(mask, np.sqrt(np.maximum(1.0 - r2, 0.0)), 0.0)

    sphere = np.flatnonzero(mask)
    n = normals.reshape(-1, 3)[sphere]
    t, b = _tangent_frame(n)
    view = np.array([0.0, 0.0, 1.0])
    # The view direction in each pixel's local frame (normal = +z).
    wo = np.stack([t @ view, b @ view, n @ view], axis=-1)

    lit_pixels, cells, cosines = [], [], []
    for light in LIGHTS:
        light = np.asarray(light)
        cos = n @ light
        lit = cos > 0.0
        wi = np.stack([t[lit] @ light, b[lit] @ light, cos[lit]], axis=-1)
        lit_pixels.append(sphere[lit])
        cells.append(cell_of_directions(wi, wo[lit]))
        cosines.append(cos[lit])

    for array in (mask, normals, *lit_pixels, *cells, *cosines):
        array.setflags(write=False)
    return SphereGeometry(mask, normals, tuple(lit_pixels), tuple(cells), tuple(cosines))


def _flat_table(table):
    table = np.asarray(table, dtype=float)
    if table.shape != TABLE_SHAPE:
        raise ValueError(f"table must have shape {TABLE_SHAPE}, got {table.shape}")
    return table.reshape(-1, 3)


def _render_flat(flat_table, light_index):
    geom = sphere_geometry()
    image = np.zeros((IMAGE_SIZE * IMAGE_SIZE, 3))
    rho = flat_table[geom.cells[light_index]]
    # Missing (negative) cells count as 0, as the protocol says.
    image[geom.lit_pixels[light_index]] = np.maximum(rho, 0.0) * geom.cosines[light_index][:, None]
    return image.reshape(IMAGE_SIZE, IMAGE_SIZE, 3)


def render_sphere(table, light_index: int) -> np.ndarray:
    """Linear render of a sphere under one of the :data:`LIGHTS`.

    Each pixel is ``rho(wi = L, wo = v) * max(0, n . L)`` with ``rho`` the
    official reader's nearest cell, so that every implementation of the
    protocol sees the same values a user's MERL reader would.

    Parameters
    ----------
    table : array_like, shape (90, 90, 180, 3)
        Reflectance table; negative (missing) cells are read as 0.
    light_index : int
        0, 1 or 2 for L1, L2, L3.

    Returns
    -------
    ndarray, shape (256, 256, 3)
        Linear radiance; zero off the sphere and where ``n . L <= 0``.
    """
    return _render_flat(_flat_table(table), light_index)


def render_all(table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three linear renders (L1, L2, L3) of a table; see :func:`render_sphere`."""
    flat = _flat_table(table)
    return tuple(_render_flat(flat, index) for index in range(len(LIGHTS)))


def exposure(reference_image) -> float:
    """Exposure ``e`` of a reference render: what maps to white in :func:`tone_map`.

    The protocol says "the 99th percentile (linear interpolation, as
    numpy.percentile) of the reference image's sphere pixel values over all
    channels".  Read literally, and that is what this does: all sphere
    pixels (``x**2 + y**2 < 1``), lit or not -- unlit ones contribute their
    zeros -- and the three channels pooled, ``numpy.percentile`` with its
    default (linear) method.  Background pixels are not included.  This
    reading reproduces the protocol's reference figures.

    A percentile rather than the maximum, so that a single highlight pixel
    of a near-mirror material does not darken the whole image.

    Parameters
    ----------
    reference_image : array_like, shape (256, 256, 3)
        Linear render of the reference table.

    Returns
    -------
    float
        The exposure; 0 for a black reference (then :func:`tone_map` is
        undefined, which only an all-zero reference can cause).
    """
    image = np.asarray(reference_image, dtype=float)
    return float(np.percentile(image[sphere_geometry().mask], EXPOSURE_PERCENTILE))


def tone_map(image, e: float) -> np.ndarray:
    """Display values ``clip(v / e, 0, 1) ** (1 / 2.2)`` of a linear image.

    Comparisons are made on display values because that is what a viewer
    judges: a relative error in a dark region counts about as much as in a
    bright one, and everything above the exposure is white.

    Parameters
    ----------
    image : array_like
        Linear values.
    e : float
        Exposure, from the *reference* render (:func:`exposure`), so that
        reference and candidate are shown alike.

    Returns
    -------
    ndarray
        Values in ``[0, 1]``, same shape as ``image``.
    """
    return np.clip(np.asarray(image, dtype=float) / e, 0.0, 1.0) ** (1.0 / GAMMA)


def _psnr(mse: float, peak: float) -> float:
    if mse == 0.0:
        return float("inf")
    return 10.0 * math.log10(peak * peak / mse)


def _render_psnr_list(reference_images, candidate_images) -> list[float]:
    mask = sphere_geometry().mask
    values = []
    for ref, cand in zip(reference_images, candidate_images):
        e = exposure(ref)
        diff = tone_map(ref[mask], e) - tone_map(cand[mask], e)
        values.append(_psnr(float(np.mean(diff * diff)), 1.0))
    return values


def _render_psnr_images(reference_images, candidate_images) -> float:
    return float(np.mean(_render_psnr_list(reference_images, candidate_images)))


def _paper_psnr_images(reference_images, candidate_images) -> float:
    values = []
    for ref, cand in zip(reference_images, candidate_images):
        e = exposure(ref)
        ref8 = np.round(255.0 * tone_map(ref, e))
        cand8 = np.round(255.0 * tone_map(cand, e))
        diff = ref8 - cand8
        values.append(_psnr(float(np.mean(diff * diff)), 255.0))
    return float(np.mean(values))


def per_image_render_psnr(reference, candidate) -> list[float]:
    """Metric 1 of each of the three images (dB), before averaging.

    For pictures and diagnostics: which light a reconstruction fails under.
    """
    return _render_psnr_list(render_all(reference), render_all(candidate))


def render_psnr(reference, candidate) -> float:
    """Metric 1, the headline: mean over the three images of tone-mapped PSNR.

    Per image, ``10 log10(1 / MSE)`` with the MSE of ``t(reference) -
    t(candidate)`` in floating point over sphere pixels and the three
    channels, both tone mapped with the reference's exposure.  No background
    (it would dilute the error by the empty area) and no 8-bit quantisation
    (it would hide errors below half a grey level).  Linear HDR PSNR was
    rejected: for near-mirror materials one highlight pixel sets the peak
    and hides every other error.

    Parameters
    ----------
    reference, candidate : array_like, shape (90, 90, 180, 3)
        Tables; the metric is not symmetric (the exposure is the reference's).

    Returns
    -------
    float
        dB; ``inf`` when the renders agree exactly.
    """
    return _render_psnr_images(render_all(reference), render_all(candidate))


def paper_psnr(reference, candidate) -> float:
    """Metric 2: PSNR of 8-bit renders, as the seed paper reports.

    Each pixel is ``round(255 * t(value))`` (reference exposure); PSNR with
    peak 255 over all 256 x 256 pixels and 3 channels, background included;
    mean of the three images.  Only for putting beside the seed's published
    table -- its scenes are unpublished, so the comparison is indicative.

    Parameters
    ----------
    reference, candidate : array_like, shape (90, 90, 180, 3)

    Returns
    -------
    float
        dB; ``inf`` when the 8-bit renders agree exactly.
    """
    return _paper_psnr_images(render_all(reference), render_all(candidate))


@functools.lru_cache(maxsize=1)
def _clamped_incoming_cosine() -> np.ndarray:
    cos = np.clip(incoming_cosine(), 0.0, 1.0).reshape(-1)
    cos.setflags(write=False)
    return cos


def log_rmse(reference, candidate) -> float:
    """Metric 3: cosine-weighted log error in BRDF space.

    ``sqrt(mean((log(1 + rho_hat cos_i) - log(1 + rho cos_i))**2))`` over the
    valid cells of the reference (all three channels >= 0) and the three
    channels, with ``cos_i`` the cell's incoming cosine at its grid angles
    (``phi_h = 0``) clamped to ``[0, 1]``.  The log compresses the specular
    peak so that it does not dominate, and the cosine weights cells by how
    much light they actually reflect.  Symmetric in the values, but the set
    of cells is the reference's.

    Negative (missing) candidate values are read as 0, as the renders do,
    so that an unfilled cell counts as a black one rather than as an
    undefined logarithm.

    Parameters
    ----------
    reference, candidate : array_like, shape (90, 90, 180, 3)

    Returns
    -------
    float
        Root-mean-square log error (natural log); 0 for identical tables.
    """
    ref = _flat_table(reference)
    cand = _flat_table(candidate)
    valid = valid_mask(ref)
    cos = _clamped_incoming_cosine()[valid][:, None]
    rho = ref[valid]
    rho_hat = np.maximum(cand[valid], 0.0)
    diff = np.log1p(rho_hat * cos) - np.log1p(rho * cos)
    return float(np.sqrt(np.mean(diff * diff)))


def evaluate(reference, candidate) -> dict[str, float]:
    """All three metrics of a candidate against a reference.

    Each table is rendered once and the renders shared by Metrics 1 and 2.

    Parameters
    ----------
    reference, candidate : array_like, shape (90, 90, 180, 3)

    Returns
    -------
    dict
        ``{"render_psnr": dB, "paper_psnr": dB, "log_rmse": float}``.
    """
    ref_images = render_all(reference)
    cand_images = render_all(candidate)
    return {
        "render_psnr": _render_psnr_images(ref_images, cand_images),
        "paper_psnr": _paper_psnr_images(ref_images, cand_images),
        "log_rmse": log_rmse(reference, candidate),
    }


def _format_db(value) -> str:
    return "inf dB" if math.isinf(value) else f"{value:.2f} dB"


def metric_lines(values) -> list[str]:
    """The three metrics of ``values`` (as :func:`evaluate` returns them) as aligned report lines.

    ::

        render PSNR (metric 1)  40.51 dB
        paper PSNR (metric 2)   41.50 dB
        log RMSE (metric 3)     0.3527
    """
    rows = [
        ("render PSNR (metric 1)", _format_db(values["render_psnr"])),
        ("paper PSNR (metric 2)", _format_db(values["paper_psnr"])),
        ("log RMSE (metric 3)", f"{values['log_rmse']:.4f}"),
    ]
    return [f"{label:<22}  {value}" for label, value in rows]
