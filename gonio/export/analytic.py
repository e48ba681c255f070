"""Analytic materials fitted to a MERL table: the parameters renderers share.

Production renderers and interchange formats (MaterialX standard_surface,
glTF 2.0 metallic-roughness, Mitsuba 3's ``principled`` plugin) take a handful
of artist parameters, not a table.  This module evaluates two such models
into MERL tables with our own numpy code and fits their parameters to a
measured table:

``principled``
    Mitsuba 3's ``principled`` BSDF (Burley's Disney BRDF as Mitsuba 3.9
    implements it) restricted to opaque isotropic reflection: Burley diffuse
    with its retro-reflection term, a GGX specular lobe whose Fresnel blends
    the exact dielectric Fresnel of ``eta(specular)`` with Schlick's towards
    ``base_color`` by ``metallic``, an untinted sheen, and a GTR1 clearcoat.
    :func:`principled_brdf` reproduces the plugin's ``eval`` divided by
    ``cos theta_o`` term by term, including where Mitsuba departs from the
    Disney notes (its clearcoat has no ``1 / (4 cos_i cos_o)``; its sheen is
    not divided by pi), because a parameter set must mean the same picture
    in our render and in Mitsuba's (tested against ``mi.load_dict(...).eval``).
``ggx``
    The glTF 2.0 core BRDF (appendix B of the specification): Lambert diffuse
    and a height-correlated Smith GGX lobe with Schlick Fresnel, mixed by
    ``metallic``; dielectric ``F0 = 0.08 * specular`` as in the principled
    model (``specular = 0.5`` is glTF's default ``F0 = 0.04``).

Both use ``alpha = roughness**2``.  The fit (:func:`fit_table`) minimises
the EVALUATION.md Metric 3 loss in the log domain, cosine-weighted,
``log(1 + rho_hat cos_i / s) - log(1 + rho cos_i / s)``, with ``s`` the
table's own brightness scale (:func:`loss_scale`; ``s = 1`` is Metric 3
exactly, which on a dark material is a linear loss), over a random subsample
of the valid cells (2,000 by default: 4,000 and 8,000 gave the same fits on
the seed materials, within 0.2 dB, at two to four times the cost), by
bounded least squares from five starting points, and reports the fitted
model's Metric 1 and Metric 3 against the whole table::

    from gonio.export.analytic import fit_table, model_table
    from gonio.reconstruction.materials import material_table

    table = material_table("merl/dark-red-paint")
    fit = fit_table(table, model="principled")
    print(fit.params, fit.render_psnr)       # MaterialParams(...), dB
    approx = model_table(fit.params)         # (90, 90, 180, 3), the fitted model as a table

An analytic model cannot represent what is not in it: anisotropy (MERL is
isotropic, so no loss there), retro-reflection beyond Burley's term, the
asymmetric or multi-lobe highlights of pearlescent and metallic-flake paints,
the colour shift of a highlight with angle, and the sharp grazing peaks of
satins and velvets.  The bench (``gonio bench export``) lists the worst
materials by Metric 1.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np

from ..errors import GonioError
from ..reconstruction.geometry import geometric_valid_mask, valid_mask
from ..reconstruction.grid import CHANNEL_SCALE, TABLE_SHAPE
from ..reconstruction.metrics import log_rmse, render_psnr, sphere_geometry
from .brdf_models import (
    BRDF,
    Geometry,
    cells_geometry,
    ggx_brdf,
    principled_brdf,
    specular_to_eta,
    valid_cells_geometry,
)

__all__ = ["MODELS", "FitError", "FitResult", "MaterialParams", "fit_table", "ggx_brdf", "model_brdf",
           "model_table", "principled_brdf", "specular_to_eta"]

#: The models :func:`fit_table` and :func:`model_table` know.
MODELS = ("principled", "ggx")

#: Parameters each model fits, in the fit's vector order after the three ``base_color`` channels.
_FITTED = {
    "principled": ("metallic", "roughness", "specular", "sheen", "clearcoat", "clearcoat_gloss"),
    "ggx": ("metallic", "roughness", "specular"),
}

#: Bounds of the fitted parameters.  ``specular`` stays above 0 because Mitsuba's principled plugin turns
#: its whole specular lobe (metallic part included) off at ``eta = 1``; ``roughness`` has a floor where
#: Mitsuba clamps ``alpha`` to 0.001 anyway.
_BOUNDS = {
    "base_color": (0.0, 1.0),
    "metallic": (0.0, 1.0),
    "roughness": (0.0316, 1.0),
    "specular": (0.01, 1.0),
    "sheen": (0.0, 1.0),
    "clearcoat": (0.0, 1.0),
    "clearcoat_gloss": (0.0, 1.0),
}

#: Loss evaluations of each starting point before the best one is refined.
SCOUT_EVALUATIONS = 12

#: Cells of the table the fit looks at, drawn among its valid cells.
DEFAULT_CELLS = 2_000


class FitError(GonioError, ValueError):
    """A fit or a model evaluation cannot run as asked (unknown model, out-of-range parameter, bad table)."""


@dataclasses.dataclass(frozen=True)
class MaterialParams:
    """Parameters of an analytic material, in the units MaterialX, glTF and Mitsuba share.

    Attributes
    ----------
    base_color : tuple of 3 floats
        Linear RGB in [0, 1]: the diffuse albedo of a dielectric, the normal-incidence
        reflectance of a metal.
    metallic : float
        0 dielectric, 1 metal, in between a blend.
    roughness : float
        Perceptual roughness; the GGX width is ``alpha = roughness**2``.
    specular : float
        Dielectric reflectance at normal incidence is ``0.08 * specular``
        (0.5 is ``F0 = 0.04``, index of refraction 1.5; :func:`specular_to_eta`).
    sheen, clearcoat, clearcoat_gloss : float
        Principled model only (0 for ``ggx``): weight of the grazing sheen lobe, weight of the second
        (GTR1) specular lobe, and its glossiness (GTR1 ``alpha`` from 0.1 at 0 to 0.001 at 1).
    model : str
        ``"principled"`` or ``"ggx"``: which BRDF the numbers are for.
    """

    base_color: tuple = (0.5, 0.5, 0.5)
    metallic: float = 0.0
    roughness: float = 0.5
    specular: float = 0.5
    sheen: float = 0.0
    clearcoat: float = 0.0
    clearcoat_gloss: float = 0.0
    model: str = "principled"

    def __post_init__(self):
        if self.model not in MODELS:
            raise FitError(f"unknown model {self.model!r}; choose from {', '.join(MODELS)}")
        color = tuple(float(c) for c in np.ravel(self.base_color))
        if len(color) != 3:
            raise FitError(f"base_color must have 3 channels (linear RGB), got {len(color)}")
        object.__setattr__(self, "base_color", color)
        for name in ("metallic", "roughness", "specular", "sheen", "clearcoat", "clearcoat_gloss"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name, value in [("base_color", c) for c in color] + [
                (n, getattr(self, n)) for n in ("metallic", "roughness", "specular", "sheen", "clearcoat",
                                                "clearcoat_gloss")]:
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise FitError(f"{name} must be a number in [0, 1], got {value!r}")
        if self.model == "ggx" and (self.sheen or self.clearcoat):
            raise FitError("the ggx model has no sheen or clearcoat; use model='principled'")

    @property
    def eta(self) -> float:
        """Index of refraction the ``specular`` value stands for (:func:`specular_to_eta`)."""
        return specular_to_eta(self.specular)

    def to_dict(self) -> dict:
        """A JSON-able dict (``base_color`` as a list), the form ``gonio fit --json`` prints."""
        data = dataclasses.asdict(self)
        data["base_color"] = list(self.base_color)
        data["eta"] = self.eta
        return data

    @classmethod
    def from_dict(cls, data) -> MaterialParams:
        """The inverse of :meth:`to_dict` (``eta`` is derived, so ignored)."""
        try:
            fields = {f.name for f in dataclasses.fields(cls)}
            return cls(**{k: v for k, v in dict(data).items() if k in fields})
        except (TypeError, ValueError) as error:
            if isinstance(error, FitError):
                raise
            raise FitError(f"bad material parameters: {error}") from None



def model_brdf(params: MaterialParams, wi, wo) -> np.ndarray:
    """The BRDF of ``params.model`` at unit directions ``wi``, ``wo`` (N, 3) in the local frame (normal +z).

    Returns an array (N, 3) in 1/sr (not multiplied by any cosine).
    """
    wi = np.atleast_2d(np.asarray(wi, dtype=float))
    wo = np.atleast_2d(np.asarray(wo, dtype=float))
    return BRDF[params.model](params, Geometry(wi, wo))


def _model_cells(params, flat_index):
    geometry = cells_geometry(flat_index)
    return BRDF[params.model](params, geometry)


def model_table(params: MaterialParams) -> np.ndarray:
    """The model evaluated on the MERL grid: a (90, 90, 180, 3) table, cells below the horizon missing.

    Each cell holds the BRDF at the cell's grid angles (``phi_h = 0``), as
    the MERL files sample it; missing cells hold ``-CHANNEL_SCALE`` (what
    reading a ``-1`` of a MERL file gives), so the table writes and renders
    like a measured one.
    """
    if not isinstance(params, MaterialParams):
        raise FitError(f"model_table takes MaterialParams, got {type(params).__name__}")
    cells, geometry = valid_cells_geometry()
    table = np.empty((int(np.prod(TABLE_SHAPE[:3])), 3))
    table[:] = -CHANNEL_SCALE
    table[cells] = BRDF[params.model](params, geometry)
    return table.reshape(TABLE_SHAPE)


@functools.lru_cache(maxsize=1)
def _render_cells():
    """Every cell the three protocol renders read (what Metric 1 of a candidate depends on)."""
    geom = sphere_geometry()
    cells = np.unique(np.concatenate(geom.cells))
    cells.setflags(write=False)
    return cells


def _render_table(params) -> np.ndarray:
    """A table holding the model only at the cells the renders read: Metric 1 of it is the full table's."""
    cells = _render_cells()
    table = np.zeros((int(np.prod(TABLE_SHAPE[:3])), 3))
    table[cells] = _model_cells(params, cells)
    return table.reshape(TABLE_SHAPE)


# --------------------------------------------------------------------------- fit


@dataclasses.dataclass
class FitResult:
    """What :func:`fit_table` found.

    Attributes
    ----------
    params : MaterialParams
    render_psnr : float
        Metric 1 (dB) of the model's table against the fitted table (the reference).
    log_rmse : float
        Metric 3 of the model's table against the fitted table, over all its valid cells:
        the loss the fit minimises (on a subsample).
    seconds : float
        Wall time of the fit (subsample, optimisation and the two metrics).
    cells : int
        Valid cells the fit looked at.
    """

    params: MaterialParams
    render_psnr: float
    log_rmse: float
    seconds: float
    cells: int

    def to_dict(self) -> dict:
        """JSON-able: ``{"model", "params", "render_psnr", "log_rmse", "seconds", "cells"}``."""
        return {"model": self.params.model, "params": self.params.to_dict(), "render_psnr": self.render_psnr,
                "log_rmse": self.log_rmse, "seconds": self.seconds, "cells": self.cells}


def _check_table(table):
    try:
        table = np.asarray(table, dtype=float)
    except (TypeError, ValueError):
        raise FitError("the table must be a numeric array of shape (90, 90, 180, 3)") from None
    if table.shape != TABLE_SHAPE:
        raise FitError(f"the table must have shape {TABLE_SHAPE}, got {table.shape}")
    if not np.all(np.isfinite(table)):
        raise FitError("the table holds NaN or infinite values; a measured table has finite values "
                       "(missing cells negative)")
    return table


def _vector_to_params(x, model):
    names = _FITTED[model]
    values = dict(zip(names, (float(v) for v in x[3:])))
    return MaterialParams(base_color=tuple(float(v) for v in x[:3]), model=model, **values)


def _starts(model, albedo):
    """Starting points: dielectric and metal, rough and glossy, coated (the loss has several basins)."""
    base = np.clip(albedo, 0.02, 0.95)
    starts = []
    for metallic, roughness, clearcoat in ((0.0, 0.5, 0.0), (0.0, 0.2, 0.0), (1.0, 0.4, 0.0), (1.0, 0.1, 0.0),
                                           (0.0, 0.5, 0.5)):
        if clearcoat and model != "principled":
            continue
        x = {"metallic": metallic, "roughness": roughness, "specular": 0.5, "sheen": 0.0, "clearcoat": clearcoat,
             "clearcoat_gloss": 0.7}
        color = np.clip(base * (3.0 if metallic else 1.0), 0.02, 0.98)
        starts.append(np.concatenate([color, [x[n] for n in _FITTED[model]]]))
    return starts


def loss_scale(values) -> float:
    """The brightness ``s`` the fit's loss ``log(1 + rho cos / s)`` divides by (``s = 1`` is Metric 3 exactly).

    Metric 3's ``log(1 + x)`` is logarithmic only where ``x = rho cos`` is
    well above 1, so on a dark material (most of MERL: diffuse ``rho cos``
    about 0.01-0.1) it is a linear loss that the highlight dominates and
    the body colour hardly counts.  Dividing by a scale tied to the
    material's own body brightness (a fifth of the median of ``rho cos``
    over the valid cells) makes the loss relative (logarithmic) for
    everything but the darkest cells, as the tone-mapped renders of Metric 1
    judge it, and keeps the highlight compressed.  A high percentile would
    not do: some measured metals (chrome-steel) hold huge grazing values in
    a tenth of their cells.
    """
    values = np.asarray(values, dtype=float)
    middle = float(np.median(values)) if values.size else 0.0
    return max(middle * LOSS_SCALE_FRACTION, 1e-6)


#: :func:`loss_scale` is this share of the median of ``rho cos``.
LOSS_SCALE_FRACTION = 0.2


def fit_table(table, model: str = "principled", *, cells: int = DEFAULT_CELLS, seed: int = 0,
              max_evaluations: int = 100) -> FitResult:
    """Fit an analytic model to a MERL table in the log domain, cosine-weighted (Metric 3's loss).

    Parameters
    ----------
    table : array_like, shape (90, 90, 180, 3)
        Reflectance in 1/sr, missing cells negative.
    model : {"principled", "ggx"}
    cells : int
        Valid cells drawn (without replacement, ``seed``) for the loss; the
        fit's cost is linear in it.  All valid cells when the table has fewer.
    seed : int
        Seed of the subsample.
    max_evaluations : int
        Budget of loss evaluations of the refinement of the best start (each start first gets
        :data:`SCOUT_EVALUATIONS`).

    Returns
    -------
    FitResult
        The parameters of the best of a few starts, with Metric 1 and Metric 3
        of the fitted model against the whole table.

    Raises
    ------
    FitError
        Unknown model, a table of the wrong shape or with NaN, or a table
        with no valid (non-negative) cell.
    """
    from scipy.optimize import least_squares

    start_time = time.perf_counter()
    if model not in MODELS:
        raise FitError(f"unknown model {model!r}; choose from {', '.join(MODELS)}")
    if int(cells) < 100:
        raise FitError(f"cells must be at least 100, got {cells}")
    table = _check_table(table)
    flat = table.reshape(-1, 3)
    valid = np.flatnonzero(valid_mask(flat) & geometric_valid_mask().reshape(-1))
    if valid.size == 0:
        raise FitError("the table has no valid cell (every cell negative): nothing to fit")
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(valid, size=min(int(cells), valid.size), replace=False))
    geometry = cells_geometry(chosen)
    cos = np.clip(geometry.cos_i, 0.0, 1.0)[:, None]
    scale = loss_scale(flat[chosen] * cos)
    cos = cos / scale
    target = np.log1p(flat[chosen] * cos)
    brdf = BRDF[model]

    names = ("base_color",) * 3 + _FITTED[model]
    lower = np.array([_BOUNDS[n][0] for n in names])
    upper = np.array([_BOUNDS[n][1] for n in names])

    def residuals(x):
        value = brdf(_vector_to_params(np.clip(x, lower, upper), model), geometry)
        return (np.log1p(value * cos) - target).ravel()

    # A diffuse albedo guess from the cells far from the highlight (theta_h > 40 degrees).
    far = geometry.cos_h < math.cos(math.radians(40.0))
    albedo = np.median(flat[chosen][far], axis=0) * np.pi if np.any(far) else np.full(3, 0.3)
    # A short run from every start, then the best one refined: most of the time goes to the one basin kept.
    def solve(x0, budget):
        return least_squares(residuals, np.clip(x0, lower, upper), bounds=(lower, upper), method="trf",
                             x_scale="jac", max_nfev=budget, diff_step=1e-4, tr_solver="lsmr")

    scouts = [solve(x0, SCOUT_EVALUATIONS) for x0 in _starts(model, albedo)]
    best = min(scouts, key=lambda r: r.cost)
    refined = solve(best.x, max_evaluations)
    best = refined if refined.cost <= best.cost else best
    x = np.clip(best.x, lower, upper)
    x = np.where(np.abs(x) < 1e-6, 0.0, x)  # an unused lobe's 1e-11 is a 0 in every format
    params = _vector_to_params(np.clip(x, lower, upper), model)
    psnr = render_psnr(table, _render_table(params))
    metric3 = log_rmse(table, model_table(params))
    return FitResult(params=params, render_psnr=psnr, log_rmse=metric3,
                     seconds=time.perf_counter() - start_time, cells=int(chosen.size))
