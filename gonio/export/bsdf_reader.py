"""Our reader of RGL ``.bsdf`` files: evaluate one as Mitsuba 3's ``measured`` plugin does, without Mitsuba.

The round trip of :mod:`.mitsuba_bsdf` (target (d) of issue 14) and the
way to bring any RGB isotropic ``.bsdf`` into gonio as a MERL table.
:class:`MeasuredBsdf` reproduces ``Measured::eval`` of
``src/bsdfs/measured.cpp`` step by step: half vector ``m``; ``u_m =
(sqrt(theta_m / (pi/2)), (phi_m - phi_i + pi) / (2 pi))``; the point of the
unit square the ``vndf`` warp maps to ``u_m`` (:meth:`.warp2d.MarginalWarp.invert`,
interpolated between the ``theta_i`` slices); ``rgb`` interpolated there;
times ``D(u_m) / (4 sigma(u_wi))`` when ``jacobian`` is set.  The result is
the plugin's ``f * cos(theta_o)`` to float32 rounding (the tests compare it
with Mitsuba at random directions).

Usage::

    from gonio.export.mitsuba_bsdf import read_bsdf, eval_bsdf
    table = read_bsdf("paint.bsdf")            # (90, 90, 180, 3), -1 where MERL files have no value
    values = eval_bsdf("paint.bsdf", wi, wo)   # f cos(theta_o) at local directions

(:mod:`.mitsuba_bsdf` re-exports everything here.)  Every problem with a
file is a :class:`BsdfFormatError` naming it: missing, truncated, not a
tensor file, spectral, anisotropic, or fields that do not fit together.
"""

from __future__ import annotations

import json
import math

import numpy as np

from ..errors import GonioError
from ..reconstruction.geometry import geometric_valid_mask, io_from_half_diff
from ..reconstruction.grid import TABLE_SHAPE, cell_angles
from .tensor_file import TensorFileError, read_tensor_file
from .warp2d import MarginalWarp, eval_bilinear, slice_weights

__all__ = ["BsdfFormatError", "MeasuredBsdf", "open_bsdf", "eval_bsdf", "read_bsdf", "read_bsdf_description"]

_CHUNK = 131072


class BsdfFormatError(GonioError, ValueError):
    """A ``.bsdf`` file cannot be read as an RGB isotropic material, or a table cannot be written as one."""


def theta_to_u(theta):
    """The format's elevation coordinate ``sqrt(theta / (pi/2))`` (MERL's theta_h warp)."""
    return np.sqrt(np.maximum(theta, 0.0) * (2.0 / math.pi))


def u_to_theta(u):
    """Inverse of :func:`theta_to_u`."""
    return u * u * (math.pi / 2.0)


def _elevation(d):
    """``acos(d_z)`` computed the plugin's stable way, ``2 asin(|d - z| / 2)``."""
    dist = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + (d[..., 2] - 1.0) ** 2)
    return 2.0 * np.arcsin(np.clip(0.5 * dist, 0.0, 1.0))


_REQUIRED = ("description", "phi_i", "theta_i", "ndf", "sigma", "vndf", "luminance", "rgb", "jacobian")


def _load_fields(path):
    try:
        fields = read_tensor_file(path)
    except TensorFileError as error:
        raise BsdfFormatError(str(error)) from None
    if "wavelengths" in fields:
        raise BsdfFormatError(
            f"{path}: is a spectral .bsdf file; only RGB files (an 'rgb' field) can be read as a table"
        )
    missing = [name for name in _REQUIRED if name not in fields]
    if missing:
        raise BsdfFormatError(f"{path}: is a tensor file but not a measured BSDF: no field {', '.join(missing)}")
    f = fields
    expect = {
        "description": (1, np.uint8), "phi_i": (1, np.float32), "theta_i": (1, np.float32), "ndf": (2, np.float32),
        "sigma": (2, np.float32), "vndf": (4, np.float32), "luminance": (4, np.float32), "rgb": (5, np.float32),
        "jacobian": (1, np.uint8),
    }
    for name, (ndim, dtype) in expect.items():
        if f[name].ndim != ndim or f[name].dtype != dtype:
            raise BsdfFormatError(
                f"{path}: field {name!r} is {f[name].dtype} of shape {f[name].shape}; the measured plugin needs "
                f"{np.dtype(dtype)} with {ndim} dimension(s)"
            )
    n_phi, n_theta = len(f["phi_i"]), len(f["theta_i"])
    rgb, vndf, lum = f["rgb"], f["vndf"], f["luminance"]
    consistent = (
        vndf.shape[:2] == (n_phi, n_theta) and lum.shape[:2] == (n_phi, n_theta)
        and rgb.shape[:3] == (n_phi, n_theta, 3)
        and rgb.shape[3:] == lum.shape[2:] and lum.shape[2] == lum.shape[3] and f["jacobian"].shape == (1,)
        and min(f["ndf"].shape + f["sigma"].shape + vndf.shape[2:] + rgb.shape[3:]) >= 2
    )
    if not consistent:
        raise BsdfFormatError(
            f"{path}: the shapes of its fields do not fit together (phi_i {n_phi}, theta_i {n_theta}, "
            f"vndf {vndf.shape}, luminance {lum.shape}, rgb {rgb.shape})"
        )
    if n_phi > 2:
        raise BsdfFormatError(
            f"{path}: is an anisotropic material ({n_phi} incident azimuths); a MERL table is isotropic"
        )
    for name in ("theta_i", "phi_i", "ndf", "sigma", "vndf", "rgb"):
        if not np.all(np.isfinite(f[name])):
            raise BsdfFormatError(f"{path}: field {name!r} holds NaN or infinite values")
    if np.any(np.diff(f["theta_i"]) <= 0) or f["theta_i"][0] < 0 or f["theta_i"][-1] > math.pi / 2 + 1e-6:
        raise BsdfFormatError(f"{path}: theta_i must rise strictly within [0, pi/2]")
    if np.any(f["sigma"] <= 0) or np.any(vndf < 0):
        raise BsdfFormatError(f"{path}: sigma must be positive and vndf non-negative")
    return fields


class MeasuredBsdf:
    """A ``.bsdf`` file loaded for evaluation as the plugin evaluates it (:func:`open_bsdf`)."""

    def __init__(self, fields, path):
        self.fields = fields
        self.params = (fields["phi_i"].astype(float), fields["theta_i"].astype(float))
        vndf = fields["vndf"].astype(float)
        try:
            self.warp = MarginalWarp(vndf.reshape((-1,) + vndf.shape[2:]))
        except ValueError:
            raise BsdfFormatError(f"{path}: a slice of vndf integrates to zero, so it is no warp") from None
        self.rgb = fields["rgb"].astype(float).reshape((-1,) + fields["rgb"].shape[2:])
        self.ndf = fields["ndf"].astype(float)[None]
        self.sigma = fields["sigma"].astype(float)[None]
        self.jacobian = bool(fields["jacobian"][0])

    def eval(self, wi, wo):
        """``f * cos(theta_o)`` (..., 3) at local directions, as ``Measured::eval`` computes it."""
        wi = np.asarray(wi, dtype=float)
        wo = np.asarray(wo, dtype=float)
        active = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        m = wi + wo
        m = m / np.linalg.norm(m, axis=-1, keepdims=True)
        theta_i, phi_i = _elevation(wi), np.arctan2(wi[..., 1], wi[..., 0])
        theta_m, phi_m = _elevation(m), np.arctan2(m[..., 1], m[..., 0])
        u_wi = np.stack([theta_to_u(theta_i), (phi_i + math.pi) / (2 * math.pi)], axis=-1)
        rel = phi_m - phi_i if len(self.params[0]) <= 2 else phi_m
        u_phi = (rel + math.pi) / (2 * math.pi)
        u_m = np.stack([theta_to_u(theta_m), u_phi - np.floor(u_phi)], axis=-1)
        pairs = slice_weights(self.params, (phi_i, theta_i))
        sample = self.warp.invert(u_m, pairs)
        spec = eval_bilinear(self.rgb, sample, pairs)
        if self.jacobian:
            zero = [(np.zeros(theta_i.shape, dtype=np.intp), np.ones(theta_i.shape))]
            scale = eval_bilinear(self.ndf, u_m, zero) / (4.0 * eval_bilinear(self.sigma, u_wi, zero))
            spec = spec * scale[..., None]
        return np.where(active[..., None], spec, 0.0)


def open_bsdf(path) -> MeasuredBsdf:
    """A checked, loaded ``.bsdf`` file whose ``eval(wi, wo)`` is :func:`eval_bsdf` without reloading it."""
    return MeasuredBsdf(_load_fields(path), path)


def eval_bsdf(path, wi, wo) -> np.ndarray:
    """``f * cos(theta_o)`` of a ``.bsdf`` file at local directions ``wi``, ``wo`` (..., 3), without Mitsuba.

    The value Mitsuba's ``measured`` plugin ``eval`` returns (``wi`` its
    ``si.wi``), computed in float64 from the file's float32 tables.
    """
    return open_bsdf(path).eval(wi, wo)


def read_bsdf(path) -> np.ndarray:
    """A ``.bsdf`` file (RGB, isotropic) as a MERL table, by evaluating it at every cell.

    Each cell measured in a MERL file (both directions above the horizon at
    its grid angles, ``phi_h = 0``) gets the file's ``f = eval / cos theta_o``
    at those directions; the others are -1, as in MERL files.

    Returns
    -------
    ndarray, shape (90, 90, 180, 3)

    Raises
    ------
    BsdfFormatError
        The file is missing, truncated, not a tensor file, spectral,
        anisotropic, or its fields do not fit together.
    """
    bsdf = open_bsdf(path)
    valid = geometric_valid_mask().reshape(-1)
    index = np.flatnonzero(valid)
    table = np.full((valid.size, 3), -1.0)
    for start in range(0, len(index), _CHUNK):
        chunk = index[start:start + _CHUNK]
        theta_h, theta_d, phi_d = cell_angles(chunk)
        wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
        table[chunk] = bsdf.eval(wi, wo) / wo[:, 2:3]
    return table.reshape(TABLE_SHAPE)


def read_bsdf_description(path) -> dict:
    """The JSON record :func:`write_bsdf` stored in a file's ``description`` (``metadata`` under its key).

    A file written elsewhere (the RGL database) has plain text there; it is
    returned as ``{"text": ...}``.
    """
    text = bytes(_load_fields(path)["description"]).decode("utf-8", errors="replace")
    try:
        record = json.loads(text)
    except ValueError:
        return {"text": text}
    return record if isinstance(record, dict) else {"text": text}
