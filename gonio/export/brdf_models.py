"""The two analytic BRDFs of :mod:`gonio.export.analytic`, lobe by lobe, in numpy.

``principled_brdf`` is Mitsuba 3's ``principled`` plugin (``eval`` over
``cos theta_o``) for an opaque isotropic material; ``ggx_brdf`` is the glTF
2.0 core BRDF.  Both take a parameter object (``MaterialParams``) and a
:class:`Geometry` of direction pairs: an isotropic BRDF of these models
depends only on four cosines per pair, so a fit computes them once for its
cells and evaluates the models many times.  Kept apart from the fit so that
each module does one job.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ..reconstruction.geometry import geometric_valid_mask, io_from_half_diff
from ..reconstruction.grid import cell_angles

__all__ = ["BRDF", "Geometry", "cells_geometry", "ggx_brdf", "principled_brdf", "specular_to_eta",
           "valid_cells_geometry"]


def specular_to_eta(specular: float) -> float:
    """Index of refraction of a ``specular`` value: ``((eta - 1) / (eta + 1))**2 = 0.08 specular``.

    The Disney convention, as Mitsuba's principled plugin converts it
    (``eta = 2 / (1 - sqrt(0.08 specular)) - 1``); MaterialX ``specular_IOR``
    and glTF ``KHR_materials_ior`` take this ``eta``.
    """
    return 2.0 / (1.0 - math.sqrt(0.08 * float(specular))) - 1.0


# --------------------------------------------------------------------------- geometry


class Geometry:
    """The four cosines an isotropic BRDF of these models depends on, per direction pair.

    ``cos_i``, ``cos_o`` (directions against the normal), ``cos_h`` (half
    vector against the normal) and ``cos_d`` (half vector against either
    direction), each of shape (N,).
    """

    def __init__(self, wi, wo):
        wi = np.asarray(wi, dtype=float)
        wo = np.asarray(wo, dtype=float)
        h = wi + wo
        h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
        self.cos_i = wi[..., 2]
        self.cos_o = wo[..., 2]
        self.cos_h = h[..., 2]
        self.cos_d = np.sum(wi * h, axis=-1)


@functools.lru_cache(maxsize=1)
def valid_cells_geometry():
    """Geometry of every geometrically valid cell, kept: :func:`model_table` of many fits reuses it."""
    cells = np.flatnonzero(geometric_valid_mask().reshape(-1))
    return cells, cells_geometry(cells)


def cells_geometry(flat_index):
    theta_h, theta_d, phi_d = cell_angles(flat_index)
    wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
    return Geometry(wi, wo)


def _schlick_weight(cos):
    m = np.clip(1.0 - cos, 0.0, 1.0)
    return m ** 5


def _ggx_d(cos_h, alpha):
    cos2 = cos_h * cos_h
    denom = cos2 * (alpha * alpha - 1.0) + 1.0
    return alpha * alpha / (np.pi * denom * denom)


def _smith_g1(cos_v, cos_vm, alpha):
    """Separable Smith G1 of GGX as Mitsuba's microfacet class: ``2 / (1 + sqrt(1 + alpha^2 tan^2))``."""
    cos2 = np.maximum(cos_v * cos_v, 1e-300)
    tan2 = np.maximum(1.0 - cos2, 0.0) / cos2
    g = 2.0 / (1.0 + np.sqrt(1.0 + alpha * alpha * tan2))
    return np.where(cos_vm * cos_v <= 0.0, 0.0, g)


def _fresnel_dielectric(cos, eta):
    """Unpolarised Fresnel reflectance of light from outside onto a dielectric of index ``eta`` (> 1)."""
    cos = np.abs(cos)
    sin_t2 = (1.0 - cos * cos) / (eta * eta)
    cos_t = np.sqrt(np.maximum(1.0 - sin_t2, 0.0))
    a_s = (cos - eta * cos_t) / (cos + eta * cos_t)
    a_p = (cos_t - eta * cos) / (cos_t + eta * cos)
    r = 0.5 * (a_s * a_s + a_p * a_p)
    return np.where(cos == 0.0, 1.0, r)


def _gtr1_d(cos_h, alpha):
    a2 = alpha * alpha
    d = (a2 - 1.0) / (np.pi * np.log(a2) * (1.0 + (a2 - 1.0) * cos_h * cos_h))
    return np.where(d * cos_h > 1e-20, d, 0.0)


def principled_brdf(params, geometry) -> np.ndarray:
    """Mitsuba 3's ``principled`` BRDF (opaque, isotropic) at direction pairs, in 1/sr, shape (N, 3).

    Term by term the plugin's ``eval`` over ``cos theta_o`` with
    ``spec_trans = anisotropic = flatness = spec_tint = sheen_tint = 0``.
    Zero where either direction is at or below the horizon.
    """
    base, p = np.asarray(params.base_color, dtype=float), params
    g = geometry
    cos_i, cos_o, cos_h, cos_d = g.cos_i, g.cos_o, g.cos_h, g.cos_d
    above = (cos_i > 0.0) & (cos_o > 0.0)
    eta = specular_to_eta(p.specular)
    alpha = max(0.001, p.roughness ** 2)
    metallic = p.metallic

    # Main specular lobe: F D G / (4 cos_i cos_o).
    f_diel = _fresnel_dielectric(cos_d, eta)
    fresnel = (1.0 - metallic) * f_diel[:, None]
    if metallic > 0.0:
        w = _schlick_weight(np.abs(cos_d))[:, None]
        fresnel = fresnel + metallic * (base + (1.0 - base) * w)
    d = _ggx_d(cos_h, alpha)
    d = np.where(d * cos_h > 1e-20, d, 0.0)
    gg = _smith_g1(cos_i, cos_d, alpha) * _smith_g1(cos_o, cos_d, alpha)
    with np.errstate(divide="ignore", invalid="ignore"):
        spec = np.where(above & (f_diel > 0.0), d * gg / (4.0 * cos_i * cos_o), 0.0)
    value = fresnel * spec[:, None]

    # Diffuse with retro-reflection (Burley), and the untinted sheen.
    diffuse_weight = 1.0 - metallic
    if diffuse_weight > 0.0:
        fo = _schlick_weight(np.abs(cos_o))
        fi = _schlick_weight(np.abs(cos_i))
        f_diff = (1.0 - 0.5 * fi) * (1.0 - 0.5 * fo)
        rr = 2.0 * p.roughness * cos_d * cos_d
        f_retro = rr * (fo + fi + fo * fi * (rr - 1.0))
        lobe = np.where(above, diffuse_weight * (f_diff + f_retro) / np.pi, 0.0)
        value = value + lobe[:, None] * base
        if p.sheen > 0.0:
            sheen = np.where(above, p.sheen * diffuse_weight * _schlick_weight(np.abs(cos_d)), 0.0)
            value = value + sheen[:, None]

    # Clearcoat: Mitsuba's eval is 0.25 clearcoat F D G |cos_o|, so the BRDF has no 1/(4 cos_i cos_o).
    if p.clearcoat > 0.0:
        alpha_cc = 0.1 + (0.001 - 0.1) * p.clearcoat_gloss
        f_cc = 0.04 + 0.96 * _schlick_weight(np.abs(cos_d))
        d_cc = _gtr1_d(cos_h, alpha_cc)
        g_cc = _smith_g1(cos_i, cos_d, 0.25) * _smith_g1(cos_o, cos_d, 0.25)
        coat = np.where(above, 0.25 * p.clearcoat * f_cc * d_cc * g_cc, 0.0)
        value = value + coat[:, None]
    return value


def ggx_brdf(params, geometry) -> np.ndarray:
    """The glTF 2.0 metallic-roughness BRDF at direction pairs, in 1/sr, shape (N, 3).

    ``mix(dielectric, metal, metallic)`` with ``metal = F(base_color) * V * D``
    and ``dielectric = (1 - F(F0)) * base_color / pi + F(F0) * V * D``,
    ``F0 = 0.08 specular``, Schlick ``F`` at ``cos_d``, GGX ``D`` and the
    height-correlated Smith visibility ``V`` (which includes ``1 / (4 cos_i cos_o)``).
    """
    base, p = np.asarray(params.base_color, dtype=float), params
    g = geometry
    cos_i, cos_o, cos_h, cos_d = g.cos_i, g.cos_o, g.cos_h, g.cos_d
    above = (cos_i > 0.0) & (cos_o > 0.0)
    alpha = max(0.001, p.roughness ** 2)
    a2 = alpha * alpha
    ci, co = np.maximum(cos_i, 0.0), np.maximum(cos_o, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        vis = 0.5 / (ci * np.sqrt(co * co * (1.0 - a2) + a2) + co * np.sqrt(ci * ci * (1.0 - a2) + a2))
    spec = np.where(above, vis * _ggx_d(cos_h, alpha), 0.0)
    w = _schlick_weight(np.abs(cos_d))
    f0 = 0.08 * p.specular
    f_diel = f0 + (1.0 - f0) * w
    dielectric = (1.0 - f_diel)[:, None] * base / np.pi + (f_diel * spec)[:, None]
    metal = (base + (1.0 - base) * w[:, None]) * spec[:, None]
    value = (1.0 - p.metallic) * dielectric + p.metallic * metal
    return np.where(above[:, None], value, 0.0)


#: The BRDF function of each model name.
BRDF = {"principled": principled_brdf, "ggx": ggx_brdf}
