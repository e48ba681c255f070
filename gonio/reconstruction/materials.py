"""Built-in analytic materials, evaluated on the MERL grid, and how a user names any material.

They let gonio run with no data file (the simulator, ``gonio demo``,
``gonio trial glossy-plastic``) and give tests tables with known physics.
Each is a standard microfacet or empirical model, energy-plausible and
reciprocal, in reflectance units (1/sr), with MERL's missing value below the
horizon:

``glossy-plastic``
    Lambertian base under a dielectric GGX coat (roughness 0.08, IOR 1.5).
``rough-metal``
    GGX conductor (roughness 0.3) with a gold-like coloured Schlick Fresnel.
``fabric``
    Oren-Nayar diffuse (sigma 0.6) plus an inverted-Gaussian sheen that
    brightens grazing angles, as velvet-like cloth does.

A material a user gives (a command's material, reference or table) means,
in this order: the file of that name when one exists; a built-in name; a
shipped measured material (:mod:`gonio.reconstruction.measured`:
``merl/dark-red-paint``, or a bare name only one database has); else a MERL
``.binary`` path.  :func:`load_material`, :func:`check_material` (checks a
file whole, for a check before a long run) and :func:`material_table`
follow that rule; :class:`UnknownMaterial` says what is accepted::

    from gonio.reconstruction.materials import check_material

    table = check_material("merl/dark-red-paint")   # or "fabric", or "gold.binary"
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import GonioError
from .geometry import geometric_valid_mask, io_from_half_diff
from .grid import CHANNEL_SCALE, TABLE_SHAPE, cell_angles


def _ggx(cos_h, roughness):
    a2 = roughness**2  # roughness is GGX alpha
    denom = cos_h**2 * (a2 - 1) + 1
    return a2 / (np.pi * denom**2)


def _smith_g1(cos_v, roughness):
    a2 = roughness**2
    cos_v = np.maximum(cos_v, 1e-6)
    return 2 * cos_v / (cos_v + np.sqrt(a2 + (1 - a2) * cos_v**2))


def _schlick(f0, cos_d):
    return f0 + (1 - f0) * (1 - cos_d[..., None]) ** 5


def _microfacet(geometry, roughness, f0):
    cos_i, cos_o, cos_h, cos_d = geometry
    d = _ggx(cos_h, roughness)
    g = _smith_g1(cos_i, roughness) * _smith_g1(cos_o, roughness)
    spec = d * g / np.maximum(4 * cos_i * cos_o, 1e-6)
    return spec[..., None] * _schlick(np.asarray(f0, dtype=float), cos_d)


def glossy_plastic(geometry):
    cos_i, cos_o, _, cos_d = geometry
    base = np.array([0.55, 0.12, 0.08]) / np.pi
    coat = _microfacet(geometry, 0.08, np.full(3, 0.04))
    transmitted = (1 - _schlick(np.full(3, 0.04), cos_i)) * (1 - _schlick(np.full(3, 0.04), cos_o))
    return base * transmitted + coat


def rough_metal(geometry):
    return _microfacet(geometry, 0.3, np.array([1.0, 0.78, 0.34]))


def fabric(geometry):
    cos_i, cos_o, cos_h, _ = geometry
    sigma2 = 0.6**2
    a = 1 - 0.5 * sigma2 / (sigma2 + 0.33)
    b = 0.45 * sigma2 / (sigma2 + 0.09)
    theta_i, theta_o = np.arccos(np.clip(cos_i, -1, 1)), np.arccos(np.clip(cos_o, -1, 1))
    alpha, beta = np.maximum(theta_i, theta_o), np.minimum(theta_i, theta_o)
    cos_phi = geometry.cos_phi
    oren = a + b * np.maximum(0, cos_phi) * np.sin(alpha) * np.tan(beta)
    sin_h2 = np.maximum(1 - cos_h**2, 0)
    sheen = 0.25 * (1 + 4 * np.exp(-(cos_h**2) / np.maximum(sin_h2, 1e-6) / 0.1)) / np.pi
    albedo = np.array([0.18, 0.45, 0.22]) / np.pi
    return albedo * oren[..., None] + 0.08 * sheen[..., None]


class _Geometry(tuple):
    """``(cos_i, cos_o, cos_h, cos_d)`` of every cell, with ``cos_phi`` for Oren-Nayar."""

    cos_phi: np.ndarray


def _grid_geometry():
    theta_h, theta_d, phi_d = cell_angles()
    wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
    cos_i, cos_o = wi[..., 2], wo[..., 2]
    geometry = _Geometry((cos_i, cos_o, np.cos(theta_h) * np.ones_like(cos_i), np.cos(theta_d) * np.ones_like(cos_i)))
    pi_ = wi[..., :2] / np.maximum(np.linalg.norm(wi[..., :2], axis=-1, keepdims=True), 1e-12)
    po = wo[..., :2] / np.maximum(np.linalg.norm(wo[..., :2], axis=-1, keepdims=True), 1e-12)
    geometry.cos_phi = np.sum(pi_ * po, axis=-1)
    return geometry


BUILTIN = {"glossy-plastic": glossy_plastic, "rough-metal": rough_metal, "fabric": fabric}


def builtin_table(name):
    """The named built-in material as a ``(90, 90, 180, 3)`` table."""
    if name not in BUILTIN:
        raise KeyError(f"no built-in material {name!r}; built-in: {', '.join(BUILTIN)}")
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        table = np.broadcast_to(BUILTIN[name](_grid_geometry()), TABLE_SHAPE).copy()
    valid = geometric_valid_mask()
    table[~valid] = -CHANNEL_SCALE
    table[valid] = np.maximum(np.nan_to_num(table[valid], nan=0.0, posinf=0.0), 0.0)
    return table


def is_builtin(name) -> bool:
    """Whether ``name`` means a built-in material: its name, unless a file of that name exists (then the file)."""
    return name in BUILTIN and not Path(name).exists()


def shipped(name):
    """``(db, name)`` of the shipped measured material ``name`` means (:mod:`.measured`), else None.

    ``merl/dark-red-paint``, or a bare name only one database has; a file of
    that name, or a built-in material's name, wins (None).  Raises
    :class:`~gonio.reconstruction.measured.MeasuredError` for a bare name
    more than one database has.
    """
    name = str(name)
    if name in BUILTIN or os.path.lexists(name):
        return None
    from .measured import resolve

    return resolve(name)


def is_named(name) -> bool:
    """Whether ``name`` means a material by name (a built-in or a shipped one) rather than a file."""
    return is_builtin(name) or shipped(name) is not None


def material_name(material) -> str:
    """The name a material goes by in files and lines: ``dark-red-paint`` for ``merl/dark-red-paint`` or
    ``x/dark-red-paint.binary``."""
    return Path(str(material)).name.removesuffix(".binary")


def _named_table(name):
    """The table of the built-in (:func:`is_builtin`) or shipped (:func:`shipped`) material ``name`` means,
    else None (``name`` is a path)."""
    if is_builtin(name):
        return builtin_table(name)
    found = shipped(name)
    if found is None:
        return None
    from .measured import load

    return load(*found)


def load_material(name_or_path):
    """The table of a material by name (a built-in, :func:`is_builtin`, or a shipped one, :func:`shipped`),
    else of the MERL file at that path."""
    table = _named_table(name_or_path)
    if table is not None:
        return table
    from .merl import read_merl

    return read_merl(name_or_path)


#: How a material may be given, for messages.
ACCEPTED = ("a built-in ({builtin}), a shipped measured material DB/NAME such as merl/dark-red-paint "
            "('gonio materials' lists them) or a MERL file NAME.binary")


def accepted() -> str:
    """What a material may be, in words for a message."""
    return ACCEPTED.format(builtin=", ".join(BUILTIN))


class UnknownMaterial(GonioError, ValueError):
    """A material that is neither a built-in name, a shipped measured material nor a MERL ``.binary`` file."""

    def __init__(self, name, what="material"):
        from .measured import unknown_hint

        shown = repr(str(name)) if len(str(name)) <= 80 else repr(str(name)[:77] + "...")
        super().__init__(f"unknown {what} {shown}{unknown_hint(str(name))}: give {accepted()}")


def check_material(name, what="material"):
    """The table of ``name`` if it is a usable material: a built-in, a shipped one, or a valid MERL table
    (read, checked whole).

    For a check *before* a long run, so that a bad reference or material
    fails in a second, not after the run: the table is read
    (:func:`~gonio.reconstruction.merl.read_merl` checks its size, header,
    values and that it has a measured cell) and dropped.  A path that is
    not a regular file (a folder, a FIFO, a device, a symlink loop, a
    ``~user`` that does not exist) is refused before anything is opened.
    Raises :class:`UnknownMaterial` for a name that is neither a built-in,
    a shipped material nor a file,
    :class:`~gonio.reconstruction.merl.MerlFormatError` for a file that is
    not a usable table; returns the table.
    """
    from ..files import check_path
    from .merl import MerlFormatError, read_merl

    name = str(name)
    table = _named_table(name)
    if table is not None:
        return table
    if not name.endswith(".binary") and not os.path.lexists(name):
        raise UnknownMaterial(name, what)

    def refuse(problem):
        return MerlFormatError(f"{what} {name}", problem)
    path, _ = check_path(name, refuse)
    try:
        return read_merl(path)
    except MerlFormatError as error:
        raise MerlFormatError(f"{what} {name}", error.problem) from None


def material_table(name):
    """The table of a material given by a user: a built-in or shipped name (:func:`is_named`) or a ``.binary`` file.

    Anything else is an :class:`UnknownMaterial`; a missing or malformed file
    fails as :func:`~gonio.reconstruction.merl.read_merl` does.
    """
    table = _named_table(name)
    if table is not None:
        return table
    if name.endswith(".binary"):
        from .merl import read_merl

        return read_merl(name)
    raise UnknownMaterial(name)
