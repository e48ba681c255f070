"""Fitted parameters as a glTF 2.0 material (``.gltf``, JSON), with the KHR extensions they need.

glTF's core material is the metallic-roughness BRDF the ``ggx`` model of
:mod:`gonio.export.analytic` evaluates (Lambert + height-correlated Smith
GGX, Schlick Fresnel), so a ``ggx`` fit is exact in glTF for
``baseColorFactor``, ``metallicFactor`` and ``roughnessFactor``; its
``specular`` goes into ``KHR_materials_ior`` (``F0 = ((ior-1)/(ior+1))^2 =
0.08 specular``).  A ``principled`` fit maps the same way plus
``KHR_materials_sheen`` (white ``sheenColorFactor`` of the sheen weight)
and ``KHR_materials_clearcoat`` (``clearcoatRoughnessFactor = sqrt(GTR1
alpha)``): the base lobes keep their meaning (Lambert in place of Burley's
diffuse), the sheen and clearcoat lobes are other functions in glTF and
carry only the fitted weight.

The file holds one material and no mesh (a valid glTF 2.0 asset that a
tool imports as a material); the fitted parameters and the provenance
record are in the material's ``extras`` (``extras.gonio``), the place glTF
gives applications.  :func:`read_gltf` reads the parameters back from the
standard fields (not the extras), which is what another tool would see.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import GonioError
from ..files import write_atomic
from .analytic import FitError, MaterialParams

__all__ = ["GltfError", "gltf_asset", "read_gltf", "write_gltf"]

GENERATOR = "gonio (fitted analytic BRDF)"


class GltfError(GonioError, ValueError):
    """A glTF file cannot be read as a gonio material (not glTF, no material, a missing factor)."""


def gltf_asset(params: MaterialParams, provenance: dict | None = None, *, name: str = "gonio-material"):
    """The ``pygltflib.GLTF2`` asset of the parameters (one material)."""
    import pygltflib

    if not isinstance(params, MaterialParams):
        raise FitError(f"expected MaterialParams (from gonio.export.analytic), got {type(params).__name__}")
    extensions = {"KHR_materials_ior": {"ior": params.eta}}
    if params.sheen > 0.0:
        extensions["KHR_materials_sheen"] = {"sheenColorFactor": [params.sheen] * 3, "sheenRoughnessFactor": 0.5}
    if params.clearcoat > 0.0:
        alpha = 0.1 + (0.001 - 0.1) * params.clearcoat_gloss
        extensions["KHR_materials_clearcoat"] = {"clearcoatFactor": params.clearcoat,
                                                 "clearcoatRoughnessFactor": math.sqrt(alpha)}
    extras = {"gonio": {"model": params.model, "params": params.to_dict(), "base_color_space": "linear sRGB",
                        "quantity": "fitted analytic BRDF (1/sr) of a measured table"}}
    if provenance is not None:
        extras["gonio"]["provenance"] = provenance
    material = pygltflib.Material(
        name=name,
        pbrMetallicRoughness=pygltflib.PbrMetallicRoughness(
            baseColorFactor=[*params.base_color, 1.0], metallicFactor=params.metallic,
            roughnessFactor=params.roughness),
        extensions=extensions,
        extras=extras,
        doubleSided=False,
    )
    return pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator=GENERATOR), materials=[material],
                           extensionsUsed=sorted(extensions))


def write_gltf(params: MaterialParams, path, provenance: dict | None = None) -> None:
    """Write a glTF 2.0 JSON file with one material of the parameters to ``path`` (atomically)."""
    write_atomic(Path(path), gltf_asset(params, provenance).to_json(indent=1) + "\n")


def read_gltf(path, model: str = "principled") -> MaterialParams:
    """The parameters of the first material of a glTF file, read from its standard fields with pygltflib.

    Raises
    ------
    GltfError
        The file is not glTF 2.0 JSON, has no material, or the material has
        no ``pbrMetallicRoughness``.
    """
    import pygltflib

    try:
        asset = pygltflib.GLTF2().load(str(path))
    except FileNotFoundError:
        raise
    except Exception as error:  # pygltflib raises JSON and dataclass errors as they come
        raise GltfError(f"{path}: not a glTF 2.0 file ({error})") from None
    if asset is None or not asset.materials:
        raise GltfError(f"{path}: the glTF file has no material")
    material = asset.materials[0]
    pbr = material.pbrMetallicRoughness
    if pbr is None:
        raise GltfError(f"{path}: the material has no pbrMetallicRoughness")
    extensions = material.extensions or {}
    ior = float(extensions.get("KHR_materials_ior", {}).get("ior", 1.5))
    specular = ((ior - 1.0) / (ior + 1.0)) ** 2 / 0.08
    values = {"base_color": tuple(pbr.baseColorFactor[:3]), "metallic": pbr.metallicFactor,
              "roughness": pbr.roughnessFactor, "specular": specular, "model": model}
    if model == "principled":
        sheen = extensions.get("KHR_materials_sheen")
        coat = extensions.get("KHR_materials_clearcoat")
        if sheen:
            values["sheen"] = max(sheen.get("sheenColorFactor", [0.0]))
        if coat:
            values["clearcoat"] = coat.get("clearcoatFactor", 0.0)
            alpha = coat.get("clearcoatRoughnessFactor", 0.0) ** 2
            values["clearcoat_gloss"] = min(max((alpha - 0.1) / (0.001 - 0.1), 0.0), 1.0)
    try:
        return MaterialParams(**values)
    except FitError as error:
        raise GltfError(f"{path}: {error}") from None
