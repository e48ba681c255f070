"""A MERL table as an RGL ``.bsdf`` file for Mitsuba 3's ``measured`` plugin, and back.

Mitsuba 3 renders measured materials in the format of Dupuy & Jakob, *An
Adaptive Parameterization for Efficient Material Acquisition and Rendering*
(SIGGRAPH Asia 2018): a Mitsuba tensor file (:mod:`.tensor_file`) whose
fields the plugin (``src/bsdfs/measured.cpp``) reads as

==============  ==========================  ==================================================
field           shape, dtype                meaning (what :func:`write_bsdf` puts there)
==============  ==========================  ==================================================
``description`` (n,) uint8                  free text: here the provenance record as JSON
``phi_i``       (1,) float32                incident azimuths: one, the table is isotropic
``theta_i``     (T,) float32                incident elevations of the slices, 0..pi/2
``ndf``         (2, 91) float32             microfacet distribution D over (u_phi, u_theta)
``sigma``       (2, 91) float32             projected area of the microfacets over u(theta_i)
``vndf``        (1, T, 64, 64) float32      visible-normal density per slice: the warp
``luminance``   (1, T, S, S) float32        luminance of ``rgb``, to importance-sample it
``rgb``         (1, T, 3, S, S) float32     reflectance on the warped grid (see below)
``jacobian``    (1,) uint8                  1: ``rgb`` is divided by D(m) / (4 sigma(wi))
``valid``       packed bits of (1, T, S, S) sample above the horizon and on a measured cell
==============  ==========================  ==================================================

with ``u(theta) = sqrt(theta / (pi/2))`` (the MERL theta_h warp) and
``u(phi) = (phi + pi) / (2 pi)``.  The plugin evaluates ``f * cos(theta_o)``
at ``(wi, wo)`` so: half vector ``m``; ``u_m = (u(theta_m), u(phi_m -
phi_i))``; the point ``s`` of the unit square the ``vndf`` warp maps to
``u_m`` (its inverse); ``rgb`` interpolated bilinearly at ``s`` and linearly
between the two nearest ``theta_i`` slices; times ``D(u_m) / (4
sigma(u(theta_i)))``.  Storing the ratio to the VNDF pdf makes the stored
values smooth (near the Fresnel albedo) even for a mirror-like peak, and the
warp puts the samples where the distribution is.

How we build it from a MERL table (our own numpy code):

* ``D`` from the retro-reflection slice ``theta_d = 0`` (``wi = wo = m``,
  where a microfacet model gives ``f = F G D / (4 cos^2)``), so ``D(theta_m)
  ~ Y(rho(theta_h = theta_m, theta_d = 0)) cos^2(theta_m)``, floored at 1e-2
  of its peak (positive, and a warp that still spends samples off the peak),
  and normalised to ``int D cos = 1``;
* ``sigma(theta_i) = int D(m) max(0, m . wi) dm`` by quadrature;
* per slice, the ``vndf`` density ``D(m) max(0, m . wi) / sigma`` on the
  ``u`` square (times the Jacobian ``2 pi^2 u sin theta_m``), floored;
* per slice, the ``rgb`` value at each node ``s`` of an S x S grid: ``u_m =``
  warp(``s``) by :class:`.warp2d.MarginalWarp` (Mitsuba's map), ``wo`` the
  reflection of ``wi`` about ``m``, ``rho(wi, wo)`` by the official MERL
  reader's nearest cell (as the protocol renders), times ``cos theta_o``,
  divided by ``D / (4 sigma)`` as the plugin will evaluate them.

The format has no free field besides ``description``, so the provenance
``metadata`` goes there as JSON (:func:`read_bsdf_description` reads it);
the plugin only logs it.  ``valid`` is not read by the plugin (the RGL
database's own tools show it); it is written so that those tools can.

:func:`read_bsdf` is the reverse: it evaluates a stored file at every MERL
cell's directions exactly as the plugin's ``eval`` does, in numpy and
without Mitsuba, and divides by ``cos theta_o``.  Where the format loses: the
table is resampled on T incident elevations and an S x S warped grid and
interpolated between them, so a round trip is not lossless; the loss is
largest for near-mirror materials (chrome-steel), whose peak is narrower
than the grid, and at grazing light (L3).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from ..jsonable import jsonable
from ..reconstruction import metrics
from ..reconstruction.geometry import cell_of_directions
from ..reconstruction.grid import TABLE_SHAPE
from .bsdf_reader import (
    BsdfFormatError,
    MeasuredBsdf,
    eval_bsdf,
    open_bsdf,
    read_bsdf,
    read_bsdf_description,
    theta_to_u,
    u_to_theta,
)
from .mitsuba_render import load_bsdf, render_all_mitsuba, render_psnr_of_images, sphere_directions
from .tensor_file import write_tensor_file
from .warp2d import MarginalWarp, eval_bilinear

__all__ = [
    "BsdfFormatError",
    "THETA_I_COUNT",
    "SAMPLE_RESOLUTION",
    "write_bsdf",
    "read_bsdf",
    "read_bsdf_description",
    "eval_bsdf",
    "MeasuredBsdf",
    "open_bsdf",
    "bsdf_check",
]

#: Incident elevations tabulated (uniform over 0..pi/2, 2 degrees apart).  Measured on chrome-steel:
#: 46 or 91 slices render alike (36.0 dB at 64 samples), so the sample grid is where bytes pay.
THETA_I_COUNT = 46
#: Side of the warped sample grid of ``rgb`` per incident elevation.  chrome-steel renders at
#: 36.0 dB with 64, 44.4 dB with 128, 45.9 dB with 192 (28 MB); 128 gives 13 MB files.
SAMPLE_RESOLUTION = 128
#: Nodes of the NDF and sigma tables in u(theta): the MERL theta_h rows and the pole.
NDF_RESOLUTION = 91
#: Grid of the VNDF warp density, (u_phi, u_theta) nodes.
VNDF_SHAPE = (64, 64)
#: Rec. 709 luminance weights of (R, G, B), for the NDF and the ``luminance`` table.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])

#: Floor of D relative to its peak.  It sets how far the warp adapts to the peak: 1e-4 follows
#: it closely, 1 ignores it.  Neither end wins everywhere (1e-4 -> 1e-2: chrome-steel 41.1 -> 44.4,
#: black-obsidian 32.0 -> 35.4, nickel 47.5 -> 43.6 dB); 1e-2 has the best worst case of those tried.
_NDF_FLOOR = 1e-2
_DENSITY_FLOOR = 1e-3


def _f32(array):
    """Values as float32 would hold them, in float64: what the plugin computes with."""
    return np.asarray(array, dtype=np.float32).astype(float)


def check_table(table):
    """``table`` as a float (90, 90, 180, 3) array, or a :class:`BsdfFormatError` saying why it cannot be exported."""
    try:
        table = np.asarray(table, dtype=float)
    except (TypeError, ValueError):
        raise BsdfFormatError(f"a table must be a numeric array of shape {TABLE_SHAPE}") from None
    if table.shape != TABLE_SHAPE:
        raise BsdfFormatError(
            f"a table must have shape {TABLE_SHAPE} (theta_h, theta_d, phi_d, RGB), got {table.shape}"
        )
    if not np.all(np.isfinite(table)):
        raise BsdfFormatError(
            "the table holds NaN or infinite values; only finite values (negative = missing) can be exported"
        )
    if not np.any(table > 0):
        raise BsdfFormatError("the table has no positive value: there is nothing to export")
    return table


def _description(metadata):
    """The ``description`` text: JSON, numpy scalars and non-finite floats made JSON-safe as everywhere in gonio."""
    if metadata is not None and not isinstance(metadata, dict):
        raise BsdfFormatError(f"metadata must be a dict (the provenance record) or None, got {type(metadata).__name__}")
    record = {"written_by": "gonio", "quantity": "BRDF (1/sr), RGB, from a MERL table", "metadata": jsonable(metadata)}
    try:
        return json.dumps(record, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise BsdfFormatError(
            f"metadata must be a JSON-able dict (it is stored as the file's description): {error}"
        ) from None


def _ndf_nodes(rho):
    """D at the NDF nodes ``u = k / 90`` from the retro-reflection slice, normalised to int D cos = 1."""
    u = np.linspace(0.0, 1.0, NDF_RESOLUTION)
    theta = u_to_theta(u)
    rows = np.minimum(np.floor(u * TABLE_SHAPE[0]).astype(int), TABLE_SHAPE[0] - 1)
    retro = rho[rows, 0, 0] @ LUMINANCE
    d = np.maximum(retro, 0.0) * np.cos(theta) ** 2
    peak = float(d.max())
    d = np.maximum(d, _NDF_FLOOR * peak if peak > 0 else 1.0)
    # int D(m) cos(theta_m) dm with D linear in u (as the plugin interpolates it): dm = 2 pi sin(theta) pi u du.
    fine = np.linspace(0.0, 1.0, 4001)
    theta_f = u_to_theta(fine)
    integrand = np.interp(fine, u, d) * np.cos(theta_f) * np.sin(theta_f) * 2.0 * math.pi ** 2 * fine
    return d / np.trapezoid(integrand, fine)


def _sigma_nodes(ndf_u):
    """Projected area ``int D(m) max(0, m . wi) dm`` at the sigma nodes ``u(theta_i) = k / 90``."""
    nodes = np.linspace(0.0, 1.0, NDF_RESOLUTION)
    u = np.linspace(0.0, 1.0, 721)
    phi = np.linspace(-math.pi, math.pi, 361)
    theta_m = u_to_theta(u)[:, None]
    d = np.interp(u, nodes, ndf_u)[:, None]
    weight = d * np.sin(theta_m) * 2.0 * math.pi ** 2 * u[:, None] * 0.5  # du dphi/(2 pi) -> dm, half from 2pi du dv
    sigma = np.empty(NDF_RESOLUTION)
    for k, theta_i in enumerate(u_to_theta(nodes)):
        cos = np.sin(theta_m) * math.sin(theta_i) * np.cos(phi)[None, :] + np.cos(theta_m) * math.cos(theta_i)
        sigma[k] = np.trapezoid(np.trapezoid(weight * np.maximum(cos, 0.0), phi, axis=1), u) / math.pi
    return sigma


def _m_of_u(u_m, phi_i=0.0):
    theta = u_to_theta(u_m[..., 0])
    phi = (2.0 * u_m[..., 1] - 1.0) * math.pi + phi_i
    s = np.sin(theta)
    return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)


def write_bsdf(table, path, *, metadata: dict | None = None, theta_i_count: int = THETA_I_COUNT,
               sample_resolution: int = SAMPLE_RESOLUTION) -> None:
    """Write a MERL table as an RGB ``.bsdf`` file that Mitsuba 3's ``measured`` plugin renders.

    Parameters
    ----------
    table : array_like, shape (90, 90, 180, 3)
        BRDF in 1/sr, MERL order; negative (missing) cells are read as 0.
    path : str or os.PathLike
        Output file, written atomically (conventionally ``*.bsdf``).
    metadata : dict, optional
        Provenance record (JSON-able); stored as JSON in the file's
        ``description``, the format's only free field.
    theta_i_count, sample_resolution : int
        Resolution of the resampling (defaults: 91 elevations, 64 x 64
        warped samples, about 6 MB); larger is closer to the table.

    Raises
    ------
    BsdfFormatError
        Wrong shape, non-finite or all-missing table, metadata not JSON-able.
    """
    table = check_table(table)
    if not (2 <= int(theta_i_count) <= 1024 and 2 <= int(sample_resolution) <= 1024):
        raise BsdfFormatError("theta_i_count and sample_resolution must be between 2 and 1024")
    description = _description(metadata)
    rho = np.maximum(table, 0.0)
    flat = rho.reshape(-1, 3)
    measured = np.all(table >= 0, axis=-1).reshape(-1)

    ndf_u = _f32(_ndf_nodes(rho))
    sigma_u = _f32(_sigma_nodes(ndf_u))
    ndf = np.stack([ndf_u, ndf_u])
    sigma = np.stack([sigma_u, sigma_u])
    thetas = _f32(np.linspace(0.0, math.pi / 2.0, int(theta_i_count)))

    # The VNDF density of every slice on the (u_phi, u_theta) nodes.
    vy, vx = VNDF_SHAPE
    grid_u = np.linspace(0.0, 1.0, vx)
    grid_v = np.linspace(0.0, 1.0, vy)
    m_nodes = _m_of_u(np.stack(np.broadcast_arrays(grid_u[None, :], grid_v[:, None]), axis=-1))
    d_nodes = np.interp(grid_u, np.linspace(0.0, 1.0, NDF_RESOLUTION), ndf_u)[None, :]
    jacobian = 2.0 * math.pi ** 2 * grid_u[None, :] * np.sin(u_to_theta(grid_u))[None, :]
    vndf = np.empty((len(thetas), vy, vx))
    for t, theta_i in enumerate(thetas):
        wi = np.array([math.sin(theta_i), 0.0, math.cos(theta_i)])
        density = d_nodes * np.maximum(m_nodes @ wi, 0.0) * jacobian
        vndf[t] = density + _DENSITY_FLOOR * density.mean() + 1e-12
    vndf = _f32(vndf)
    warp = MarginalWarp(vndf)

    n = int(sample_resolution)
    nodes = np.linspace(0.0, 1.0, n)
    square = np.stack(np.broadcast_arrays(nodes[None, :], nodes[:, None]), axis=-1).reshape(-1, 2)
    rgb = np.empty((len(thetas), 3, n, n))
    valid = np.empty((len(thetas), n, n), dtype=bool)
    sigma_pairs = [(np.zeros(1, dtype=np.intp), np.ones(1))]
    for t, theta_i in enumerate(thetas):
        wi = np.array([math.sin(theta_i), 0.0, math.cos(theta_i)])
        pairs = [(np.full(len(square), t), np.ones(len(square)))]
        u_m = warp.sample(square, pairs)
        m = _m_of_u(u_m)
        wo = 2.0 * (m @ wi)[:, None] * m - wi
        cos_o = wo[:, 2]
        above = cos_o > 0.0
        wi_all = np.broadcast_to(wi, wo.shape)
        cells = cell_of_directions(wi_all, np.where(above[:, None], wo, [0.0, 0.0, 1.0]))
        f = np.where(above[:, None], flat[cells], 0.0) * np.maximum(cos_o, 0.0)[:, None]
        d = eval_bilinear(ndf[None], u_m, [(np.zeros(len(square), dtype=np.intp), np.ones(len(square)))])
        s = eval_bilinear(sigma[None], np.array([[float(theta_to_u(theta_i)), 0.5]]), sigma_pairs)[0]
        rgb[t] = (f * (4.0 * s) / d[:, None]).T.reshape(3, n, n)
        valid[t] = (above & measured[cells]).reshape(n, n)
    luminance = np.einsum("tcyx,c->tyx", rgb, LUMINANCE)
    luminance = np.maximum(luminance, 0.0) + _DENSITY_FLOOR * max(float(luminance.mean()), 1e-12)

    write_tensor_file(path, {
        "description": description,
        "phi_i": np.zeros(1, dtype=np.float32),
        "theta_i": thetas.astype(np.float32),
        "ndf": ndf.astype(np.float32),
        "sigma": sigma.astype(np.float32),
        "vndf": vndf[None].astype(np.float32),
        "luminance": luminance[None].astype(np.float32),
        "rgb": rgb[None].astype(np.float32),
        "jacobian": np.ones(1, dtype=np.uint8),
        "valid": np.packbits(valid[None].reshape(-1)),
    })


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
