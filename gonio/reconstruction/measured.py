"""The measured materials that ship with gonio: 159 neural fits of three measured BRDF databases.

``measured_data/`` holds, unchanged, the pre-trained networks of Sztrajman,
Rainer, Ritschel and Weyrich, "Neural BRDF Representation and Importance
Sampling" (Computer Graphics Forum 40(6), 2021; MIT licence, see
``measured_data/README.md``), one small ReLU network (6-21-21-3, output
``exp(y) - 1``) per material, fitted to a measured table of:

``merl``
    the 100 materials of the MERL database (Matusik et al. 2003);
``rgl``
    51 isotropic materials of the RGL-EPFL database (Dupuy and Jakob 2018);
``nielsen``
    8 materials of Nielsen, Jensen and Ramamoorthi 2015.

A material is named ``DB/NAME`` (``merl/dark-red-paint``), or by its bare
name when only one database has it.  :func:`evaluate` runs its network on
the MERL grid (in float32, as the fits were made) and gives the table in
reflectance units, -``CHANNEL_SCALE`` below the horizon as
:func:`~gonio.reconstruction.merl.read_merl` gives a measured file's -1.
:func:`table_path` keeps the table as a MERL ``.binary`` file in the user's
cache (``$GONIO_CACHE_DIR``, else ``~/.cache/gonio``, under
``tables/DB/NAME.binary``), written once, atomically; for ``merl``, a
folder named by ``$GONIO_MERL_DIR`` holding ``NAME.binary`` overrides the
cache.  The tables are neural fits of measured data: close to the
measurements, but smoother than them.

Examples
--------
>>> from gonio.reconstruction import measured
>>> measured.resolve("dark-red-paint")
('merl', 'dark-red-paint')
>>> table = measured.load("merl", "dark-red-paint")   # (90, 90, 180, 3), 1/sr
>>> path = measured.table_path("rgl", "cardboard_rgb")  # a .binary any MERL reader takes
"""

from __future__ import annotations

import difflib
import functools
import os
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import GonioError
from ..files import write_atomic
from .geometry import geometric_valid_mask
from .grid import CHANNEL_SCALE, GRID_SHAPE, TABLE_SHAPE, cell_angles
from .merl import FILE_BYTES, MERL_DIMENSIONS, MerlFormatError, read_merl

__all__ = ["DATABASES", "MeasuredError", "cache_dir", "describe", "evaluate", "load", "names", "resolve",
           "table_path", "unknown_hint", "write_table"]

#: The shipped databases, in the order they are listed.
DATABASES = ("merl", "rgl", "nielsen")

#: What each database is, for listings.
SOURCES = {
    "merl": "MERL BRDF database (Matusik et al. 2003)",
    "rgl": "RGL-EPFL isotropic materials (Dupuy and Jakob 2018)",
    "nielsen": "Nielsen, Jensen and Ramamoorthi 2015",
}

#: Environment variable of the cache folder (default ``~/.cache/gonio``).
CACHE_DIR_VAR = "GONIO_CACHE_DIR"
#: Environment variable of a folder of ``NAME.binary`` MERL tables used instead of the cache (``merl`` only).
MERL_DIR_VAR = "GONIO_MERL_DIR"

#: Longest text :func:`resolve` considers a material name (names are at most 31 characters).
MAX_NAME_LENGTH = 200

_DATA = "measured_data"
_LAYERS = ("w1", "b1", "w2", "b2", "w3", "b3")
#: theta_h rows evaluated at once (about 10 MB of activations each time).
_ROWS_PER_CHUNK = 6


class MeasuredError(GonioError, ValueError):
    """An unknown database or material, or a bare name that more than one database has."""


def _check_db(db) -> str:
    if db not in DATABASES:
        shown = repr(db) if len(repr(db)) <= 40 else repr(db)[:37] + "..."
        raise MeasuredError(f"unknown database {shown}: the shipped databases are {', '.join(DATABASES)}")
    return db


@functools.cache
def _networks(db):
    """Every network of ``db``: ``(names, {layer: array})``, read once per process from the package data."""
    with resources.files(__package__).joinpath(_DATA, f"nbrdf_{db}.npz").open("rb") as f, np.load(f) as data:
        layers = {key: np.ascontiguousarray(data[key], dtype=np.float32) for key in _LAYERS}
        listed = tuple(str(n) for n in data["names"])
    return listed, layers


@functools.lru_cache(maxsize=1)
def _catalogue():
    """``{db: names}`` of every shipped database."""
    return {db: _networks(db)[0] for db in DATABASES}


def names(db) -> list[str]:
    """The names of the materials of database ``db`` (``merl``, ``rgl`` or ``nielsen``), in their order."""
    return list(_catalogue()[_check_db(db)])


def _check_name(db, name) -> int:
    listed = _catalogue()[_check_db(db)]
    if name in listed:
        return listed.index(name)
    shown = repr(name) if len(repr(name)) <= 60 else repr(name)[:57] + "..."
    close = difflib.get_close_matches(str(name), listed, n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    raise MeasuredError(f"no material {shown} in {db}{hint}; 'gonio materials --db {db}' lists its "
                        f"{len(listed)} materials")


def _network_inputs(rows):
    """The six network inputs ``(hx, hy, hz, dx, dy, dz)`` (``phi_h = 0``) of theta_h rows ``rows``, float32."""
    theta_h, theta_d, phi_d = cell_angles()
    theta_h = theta_h[rows]
    x = np.empty((theta_h.shape[0],) + GRID_SHAPE[1:] + (6,), dtype=np.float32)
    for column, value in enumerate((np.sin(theta_h), 0.0, np.cos(theta_h), np.sin(theta_d) * np.cos(phi_d),
                                    np.sin(theta_d) * np.sin(phi_d), np.cos(theta_d))):
        x[..., column] = value  # each value rounded to float32 once, as the fits were evaluated
    return x.reshape(-1, 6)


def _layer(a, weights, bias, relu=True):
    out = a @ weights
    out += bias
    return np.maximum(out, 0, out=out) if relu else out


def _stored_values(db, name):
    """The material's values in MERL file units, ``(90, 90, 180, 3)``: reflectance / scale, -1 below the horizon."""
    index = _check_name(db, name)
    w = {key: value[index] for key, value in _networks(db)[1].items()}
    stored = np.empty(TABLE_SHAPE, dtype=np.float64)
    for start in range(0, GRID_SHAPE[0], _ROWS_PER_CHUNK):
        rows = slice(start, min(start + _ROWS_PER_CHUNK, GRID_SHAPE[0]))
        a = _layer(_layer(_network_inputs(rows), w["w1"], w["b1"]), w["w2"], w["b2"])
        y = np.exp(_layer(a, w["w3"], w["b3"], relu=False))
        y -= np.float32(1)
        np.maximum(y, np.float32(0), out=y)
        np.divide(y.reshape((-1,) + TABLE_SHAPE[1:]), CHANNEL_SCALE, out=stored[rows])
    stored[~geometric_valid_mask()] = -1.0
    return stored


def evaluate(db, name) -> np.ndarray:
    """The table of material ``name`` of database ``db``, computed from its network.

    Returns
    -------
    ndarray
        ``float64`` of shape ``(90, 90, 180, 3)`` in 1/sr, exactly what
        :func:`~gonio.reconstruction.merl.read_merl` returns for the material's
        MERL file (cells below the horizon hold ``-CHANNEL_SCALE``).

    Raises
    ------
    MeasuredError
        For an unknown database or material.
    """
    stored = _stored_values(db, name)
    np.multiply(stored, CHANNEL_SCALE, out=stored)
    return stored


def cache_dir() -> Path:
    """gonio's cache folder: ``$GONIO_CACHE_DIR``, else ``~/.cache/gonio`` (not created here)."""
    value = os.environ.get(CACHE_DIR_VAR)
    return Path(value).expanduser() if value else Path("~/.cache/gonio").expanduser()


def _override(db, name):
    """``$GONIO_MERL_DIR/NAME.binary`` when it is a file (``merl`` only), else None."""
    folder = os.environ.get(MERL_DIR_VAR)
    if db != "merl" or not folder:
        return None
    path = Path(folder).expanduser() / f"{name}.binary"
    return path if path.is_file() else None


def _cached(db, name, cache):
    return Path(cache if cache is not None else cache_dir() / "tables").expanduser() / db / f"{name}.binary"


def write_table(path, db, name) -> None:
    """Write the material as a MERL ``.binary`` file at ``path`` (its folder created), atomically.

    The file holds the values :func:`evaluate` scales (reflectance over the
    channel scale, -1 below the horizon), byte for byte what
    ``nbrdf_to_merl.py`` writes for it.
    """
    stored = _stored_values(db, name)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(f):
        f.write(np.array(MERL_DIMENSIONS, dtype="<i4").tobytes())
        f.write(memoryview(np.ascontiguousarray(np.moveaxis(stored, -1, 0), dtype="<f8")).cast("B"))

    write_atomic(path, write)


def table_path(db, name, cache=None) -> Path:
    """A MERL ``.binary`` file of the material, written into the cache on first use.

    Parameters
    ----------
    db, name : str
        The database and the material's name in it.
    cache : path, optional
        Folder of the cached tables (default ``cache_dir() / "tables"``);
        the file is ``CACHE/DB/NAME.binary``.

    Returns
    -------
    Path
        For ``merl``, ``$GONIO_MERL_DIR/NAME.binary`` when that file
        exists; else the cached file, written (temporary file, then
        ``os.replace``) when missing or not of a MERL table's size, so a
        reader never sees half a table.

    Raises
    ------
    MeasuredError
        For an unknown database or material.
    OSError
        If the cache folder cannot be written.
    """
    _check_name(db, name)
    override = _override(db, name) if cache is None else None
    if override is not None:
        return override
    path = _cached(db, name, cache)
    try:
        fresh = path.stat().st_size == FILE_BYTES
    except OSError:
        fresh = False
    if not fresh:
        write_table(path, db, name)
    return path


def load(db, name, cache=None) -> np.ndarray:
    """The material's table, read from its file (:func:`table_path`); a damaged cached file is written again.

    When the cache cannot be written (a read-only home), the table is
    computed (:func:`evaluate`) instead: the same numbers.
    """
    try:
        path = table_path(db, name, cache)
    except OSError:
        return evaluate(db, name)
    try:
        return read_merl(path)
    except MerlFormatError:
        if cache is None and path == _override(db, name):
            raise  # the user's own file: say what is wrong with it
    write_table(path, db, name)
    return read_merl(path)


def resolve(text):
    """``(db, name)`` of the shipped material ``text`` names, or None if it names none.

    ``text`` is ``DB/NAME`` (``merl/dark-red-paint``) or a bare ``NAME``
    that only one database has.  None for anything else (an unknown
    database or name, a path), so that a caller can go on to read a file;
    a caller that accepts files first checks whether one exists by that
    name (a file wins, as it does over a built-in material's name).

    Raises
    ------
    MeasuredError
        For a bare name that more than one database has, listing the
        qualified names to choose from.
    """
    if not isinstance(text, str) or not text or len(text) > MAX_NAME_LENGTH:
        return None
    catalogue = _catalogue()
    db, slash, name = text.partition("/")
    if slash:
        return (db, name) if name in catalogue.get(db, ()) else None
    found = [db for db in DATABASES if text in catalogue[db]]
    if len(found) > 1:
        raise MeasuredError(f"material {text!r} is in more than one database; give one of "
                            + ", ".join(f"{db}/{text}" for db in found))
    return (found[0], text) if found else None


def unknown_hint(text) -> str:
    """A hint for a material name no database has: the close shipped names, or ''."""
    if not isinstance(text, str) or len(text) > MAX_NAME_LENGTH:
        return ""
    catalogue = _catalogue()
    db, slash, name = text.partition("/")
    if slash and db in catalogue:
        pool, prefix = catalogue[db], f"{db}/"
    elif slash:
        return ""
    else:
        pool, prefix = [n for listed in catalogue.values() for n in listed], ""
    close = difflib.get_close_matches(name if slash else text, pool, n=3)
    return f" (did you mean {', '.join(prefix + n for n in close)}?)" if close else ""


def describe(db=None) -> list[dict]:
    """One record per shipped material (of ``db``, or of every database), for listings.

    Each record: ``db``, ``name``, ``qualified`` (``DB/NAME``), ``unique``
    (whether the bare name is enough), ``source`` (the database) and
    ``cached`` (whether its table is in the cache already).  Nothing is
    evaluated.
    """
    dbs = DATABASES if db is None else (_check_db(db),)
    catalogue = _catalogue()
    counts = {}
    for listed in catalogue.values():
        for name in listed:
            counts[name] = counts.get(name, 0) + 1
    records = []
    for each in dbs:
        for name in catalogue[each]:
            path = _override(each, name) or _cached(each, name, None)
            try:
                cached = path.stat().st_size == FILE_BYTES
            except OSError:
                cached = False
            records.append({"db": each, "name": name, "qualified": f"{each}/{name}", "unique": counts[name] == 1,
                            "source": SOURCES[each], "cached": cached})
    return records
