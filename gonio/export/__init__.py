"""Take a table to a renderer: the export formats, each a writer, and the provenance record beside each file.

Five formats (:data:`FORMATS`), named as ``gonio export --format`` and
``GET /runs/{id}/export?format=`` name them:

``merl``
    the MERL ``.binary`` table itself (lossless; no metadata field, so the
    record is only in the sidecar);
``mitsuba``
    the RGL-EPFL tensor file (Dupuy and Jakob 2018) Mitsuba 3's ``measured``
    plugin and pbrt-v4 read (:mod:`gonio.export.mitsuba_bsdf`; the record as
    JSON in its ``description`` field);
``materialx``, ``gltf``, ``mitsuba-scene``
    an analytic model fitted to the table (:mod:`gonio.export.analytic`),
    written as a MaterialX document, a glTF 2.0 material and a Mitsuba 3
    ``<bsdf type="principled">`` fragment (the record, with the fit's
    parameters and its Metric 1 against the table, inside each).

:func:`export_table` writes one, then its sidecar ``OUT.provenance.json``
(:mod:`gonio.export.provenance`): the record plus ``output`` (the file's
name, size and SHA-256, so the two can be matched)::

    from gonio.export import export_table
    from gonio.export.provenance import table_record
    from gonio.reconstruction.materials import material_table

    table = material_table("merl/dark-red-paint")
    record = export_table(table, "mitsuba", "dark-red-paint.bsdf", table_record("merl/dark-red-paint"))
    record["output"]["sha256"]

The writers of the ``mitsuba`` and fitted formats are imported only when
used, so ``import gonio.export`` stays light; a missing one is an
:class:`ExportError` naming it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from ..errors import GonioError
from ..jsonable import jsonable

__all__ = ["FORMATS", "MODELS", "ExportError", "ExportFormat", "export_table", "fit_summary", "fit_table",
           "get_format"]

#: The analytic models a fitted format may use (``gonio.export.analytic.fit_table``'s ``model``).
MODELS = ("principled", "ggx")


class ExportError(GonioError, ValueError):
    """A table that cannot be exported as asked: an unknown format or model, a writer that is not there."""


@dataclass(frozen=True)
class ExportFormat:
    """One export format: its name, file suffix, media type, what it is, and its writer.

    ``writer`` is ``"module:function"`` under :mod:`gonio.export`; a table
    format's writer is called ``(table, path, record)``, a fitted format's
    ``(params, path, record)``.  ``embeds`` says where the record goes
    inside the file (None: only the sidecar has it).
    """

    name: str
    suffix: str
    media_type: str
    what: str
    writer: str
    fitted: bool
    embeds: str | None
    lossless: bool

    def write(self, table_or_params, path, record):
        """Call the writer; :class:`ExportError` if its module is not there."""
        module, function = self.writer.split(":")
        try:
            target = getattr(importlib.import_module(module, __name__), function)
        except ImportError as error:
            if getattr(error, "name", None) and error.name.startswith("gonio"):
                raise ExportError(f"format {self.name!r} is not available in this gonio: its writer "
                                  f"{module.lstrip('.')} is missing ({error})") from None
            raise
        if self.name == "merl":
            return target(path, table_or_params)
        if self.embeds is None:
            return target(table_or_params, path)
        keyword = "metadata" if self.name == "mitsuba" else "provenance"
        return target(table_or_params, path, **{keyword: record})


#: Every format, by name, in the order help texts list them.
FORMATS = {f.name: f for f in (
    ExportFormat("merl", ".binary", "application/octet-stream",
                 "the MERL .binary table (lossless, every reader of the MERL database takes it)",
                 "..reconstruction.merl:write_merl", fitted=False, embeds=None, lossless=True),
    ExportFormat("mitsuba", ".bsdf", "application/octet-stream",
                 "an RGL-EPFL tensor file for Mitsuba 3's measured plugin (Dupuy and Jakob 2018)",
                 ".mitsuba_bsdf:write_bsdf", fitted=False, embeds="the tensor file's description field (JSON)",
                 lossless=False),
    ExportFormat("materialx", ".mtlx", "application/xml",
                 "a MaterialX document of the fitted analytic model",
                 ".materialx_doc:write_materialx", fitted=True, embeds="the document", lossless=False),
    ExportFormat("gltf", ".gltf", "model/gltf+json",
                 "a glTF 2.0 file with one material of the fitted model (pbrMetallicRoughness)",
                 ".gltf_material:write_gltf", fitted=True, embeds="the material's extras", lossless=False),
    ExportFormat("mitsuba-scene", ".xml", "application/xml",
                 "a Mitsuba 3 scene fragment <bsdf type=\"principled\"> of the fitted model",
                 ".mitsuba_scene:write_mitsuba_scene", fitted=True, embeds="an XML comment", lossless=False),
)}


def get_format(name) -> ExportFormat:
    """The format named ``name``; :class:`ExportError` naming the accepted ones otherwise."""
    found = FORMATS.get(str(name))
    if found is None:
        shown = repr(str(name)) if len(str(name)) <= 40 else repr(str(name)[:37] + "...")
        raise ExportError(f"unknown export format {shown}: give one of {', '.join(FORMATS)}")
    return found


def _check_model(model):
    if model not in MODELS:
        raise ExportError(f"unknown analytic model {model!r}: give one of {', '.join(MODELS)}")
    return model


def fit_table(table, model="principled"):
    """The analytic ``model`` fitted to ``table`` (:func:`gonio.export.analytic.fit_table`), for a fitted format."""
    from .analytic import fit_table as fit

    return fit(table, model=_check_model(model))


def fit_summary(fit, model) -> dict:
    """What a fit goes into the record as: the model, its parameters, its Metric 1 and log error against the table."""
    summary = {"model": model, "params": fit.params.to_dict(),
               "render_psnr_against_table": fit.render_psnr,
               "log_rmse_against_table": fit.log_rmse,
               "seconds": fit.seconds,
               "what": "an analytic model fitted to the table in the log domain (cosine-weighted, as Metric 3); "
                       "render_psnr_against_table is Metric 1 of the model's table against the table: what the "
                       "fit loses"}
    return jsonable(summary)


def export_table(table, format_name, path, record, *, model="principled", fit=None) -> dict:
    """Write ``table`` as ``format_name`` to ``path`` with ``record`` inside (where the format has room), then the
    sidecar ``PATH.provenance.json``; the sidecar's record (``record`` + ``fit`` + ``output``).

    Parameters
    ----------
    table : array (90, 90, 180, 3)
        The table, f_r in 1/sr.
    format_name : str
        One of :data:`FORMATS`.
    path : path
        The file to write (its folder must exist).
    record : dict
        The provenance record (:func:`~gonio.export.provenance.run_record` or
        :func:`~gonio.export.provenance.table_record`).
    model : str
        The analytic model of a fitted format (:data:`MODELS`).
    fit : optional
        A fit already made of this table with this model (the service keeps one per estimate), else one is made.
    """
    from .provenance import output_record, write_sidecar

    spec = get_format(format_name)
    path = Path(path)
    record = dict(record)
    if spec.fitted:
        _check_model(model)
        fit = fit if fit is not None else fit_table(table, model)
        record["fit"] = fit_summary(fit, model)
        spec.write(fit.params, path, record)
    else:
        spec.write(table, path, record)
    record["output"] = output_record(path, spec.name, embedded=spec.embeds is not None)
    record["output"]["embedded_in"] = spec.embeds
    record["output"]["lossless"] = spec.lossless
    write_sidecar(path, record)
    return record
