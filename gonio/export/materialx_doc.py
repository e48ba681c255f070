"""Fitted parameters as a MaterialX document: a ``standard_surface`` shader and its ``surfacematerial``.

Autodesk Standard Surface is the MaterialX library's reference uber-shader
(OpenPBR descends from it), and DCC tools, USD and renderers read it.  How
our parameters land in it:

=================  =========================  ============================================
ours               standard_surface input     note
=================  =========================  ============================================
base_color         base_color (base = 1)      linear RGB (the document says ``lin_rec709``)
metallic           metalness
roughness          specular_roughness         both square it to the GGX alpha
specular           specular_IOR = eta         ``F0 = 0.08 specular = ((eta-1)/(eta+1))^2``
sheen              sheen (white sheen_color)  a different lobe shape: approximate
clearcoat          coat, coat_roughness       ``coat_roughness = sqrt(GTR1 alpha)``: approximate
=================  =========================  ============================================

Exact in meaning for the base, metal and specular lobes up to the diffuse
model (standard_surface's Oren-Nayar at ``diffuse_roughness = 0`` is
Lambert, where the principled model adds Burley's retro-reflection); the
sheen and coat lobes of MaterialX are other functions than Mitsuba's
principled ones, so those two carry the fitted weight, not the same
picture.  The provenance record goes into the root element as the
attribute ``gonio_provenance`` (JSON text); MaterialX keeps unknown
attributes and its validation accepts them.

:func:`write_materialx` writes the document and validates it against the
installed MaterialX standard libraries first (:func:`validate_materialx`
validates any document), so a file on disk has passed ``doc.validate()``.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

from ..errors import GonioError
from ..files import write_atomic
from .analytic import FitError, MaterialParams

__all__ = ["MaterialXError", "materialx_document", "materialx_string", "validate_materialx", "write_materialx"]

#: Name of the shader node and of the material node in the document.
SHADER_NAME = "SR_gonio"
MATERIAL_NAME = "M_gonio"


class MaterialXError(GonioError, ValueError):
    """A MaterialX document does not validate, or cannot be read."""


def _mx():
    import MaterialX as mx

    return mx


@functools.lru_cache(maxsize=1)
def _libraries():
    """The installed MaterialX data libraries (standard_surface's node definition among them), loaded once."""
    mx = _mx()
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def _inputs(params: MaterialParams) -> list[tuple[str, str, object]]:
    """``(input, kind, value)`` of the shader: kind "color3" or "float"."""
    coat_alpha = 0.1 + (0.001 - 0.1) * params.clearcoat_gloss
    return [
        ("base", "float", 1.0),
        ("base_color", "color3", params.base_color),
        ("diffuse_roughness", "float", 0.0),
        ("metalness", "float", params.metallic),
        ("specular", "float", 1.0),
        ("specular_color", "color3", (1.0, 1.0, 1.0)),
        ("specular_roughness", "float", params.roughness),
        ("specular_IOR", "float", params.eta),
        ("sheen", "float", params.sheen),
        ("sheen_color", "color3", (1.0, 1.0, 1.0)),
        ("coat", "float", params.clearcoat),
        ("coat_roughness", "float", math.sqrt(coat_alpha)),
        ("coat_IOR", "float", 1.5),
    ]


def materialx_document(params: MaterialParams, provenance: dict | None = None):
    """The ``MaterialX.Document`` of the parameters (libraries not imported into it)."""
    if not isinstance(params, MaterialParams):
        raise FitError(f"expected MaterialParams (from gonio.export.analytic), got {type(params).__name__}")
    mx = _mx()
    doc = mx.createDocument()
    doc.setColorSpace("lin_rec709")
    shader = doc.addNode("standard_surface", SHADER_NAME, "surfaceshader")
    for name, kind, value in _inputs(params):
        if kind == "color3":
            shader.setInputValue(name, mx.Color3(*(float(c) for c in value)))
        else:
            shader.setInputValue(name, float(value))
    material = doc.addMaterialNode(MATERIAL_NAME, shader)
    material.setDocString(f"gonio: fitted {params.model} model of a measured BRDF (see gonio_provenance)")
    if provenance is not None:
        doc.setAttribute("gonio_provenance", json.dumps(provenance, sort_keys=True, default=str))
    return doc


def materialx_string(params: MaterialParams, provenance: dict | None = None) -> str:
    """The document as ``.mtlx`` text."""
    mx = _mx()
    return mx.writeToXmlString(materialx_document(params, provenance))


def validate_materialx(text: str) -> None:
    """Validate ``.mtlx`` text against the installed MaterialX libraries; raise :class:`MaterialXError` if not.

    Reads the text into a fresh document, imports the standard libraries
    (so every node must match a node definition there, and every input its
    type) and runs ``doc.validate()``.
    """
    mx = _mx()
    doc = mx.createDocument()
    try:
        mx.readFromXmlString(doc, text)
    except Exception as error:  # MaterialX raises its own ExceptionParseError
        raise MaterialXError(f"not a MaterialX document: {error}") from None
    doc.importLibrary(_libraries())
    ok, message = doc.validate()
    if not ok:
        raise MaterialXError(f"the MaterialX document does not validate: {' '.join(message.split())}")
    for node in doc.getNodes():
        if node.getNodeDef() is None:
            raise MaterialXError(f"node {node.getName()!r} ({node.getCategory()}) has no definition in the "
                                 "MaterialX libraries")


def write_materialx(params: MaterialParams, path, provenance: dict | None = None) -> None:
    """Write a validated MaterialX document (standard_surface + surfacematerial) of the parameters to ``path``."""
    text = materialx_string(params, provenance)
    validate_materialx(text)
    write_atomic(Path(path), text)
