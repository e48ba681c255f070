"""Read and write isotropic BRDF tables in the MERL ``.binary`` format.

The MERL BRDF database (Matusik et al. 2003) stores each material as one
binary file, and the official reader (``BRDFRead.cpp``) defines the format:

* a header of three little-endian ``int32``: ``n_theta_h = 90``,
  ``n_theta_d = 90``, ``n_phi_d = 180``;
* then ``3 * 90 * 90 * 180 = 4,374,000`` little-endian ``float64`` values:
  all of red, then all of green, then all of blue;
* within a channel the cell ``(theta_h index i, theta_d index j, phi_d
  index k)`` is at flat position ``k + 180 * (j + 90 * i)``;
* a stored value times the channel scale (``grid.CHANNEL_SCALE``:
  1/1500, 1.15/1500, 1.66/1500 for red, green, blue) is the reflectance in
  1/sr;
* cells that were not measured (the incoming or outgoing direction is below
  the horizon, 23.8 % of the grid) hold a negative value, -1 in the
  published files.

A file is therefore exactly ``12 + 8 * 4,374,000 = 34,992,012`` bytes.  Only
this standard 90 x 90 x 180 grid is accepted: every other part of gonio
(lookups, sampling, metrics) assumes it, and a file with other dimensions is
far more often a truncated or foreign file than a genuine variant.

In memory gonio holds a table as a ``float64`` array of shape
``grid.TABLE_SHAPE = (90, 90, 180, 3)`` indexed ``(theta_h, theta_d, phi_d,
channel)`` in reflectance units.  :func:`read_merl` and :func:`write_merl`
convert between the two; every value, negatives included, is just scaled, so
that reading and writing back reproduces a file (header byte for byte,
values to within a few ulps).  Any problem with a file is reported as a
:class:`MerlFormatError` naming the file and what is wrong with it.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from ..errors import GonioError
from ..files import write_atomic
from .grid import CHANNEL_SCALE, GRID_SHAPE, N_CELLS, TABLE_SHAPE

__all__ = [
    "MerlFormatError",
    "read_merl",
    "write_merl",
    "MERL_DIMENSIONS",
    "HEADER_BYTES",
    "FILE_BYTES",
]

#: Grid dimensions ``(n_theta_h, n_theta_d, n_phi_d)`` the header must hold.
MERL_DIMENSIONS = GRID_SHAPE
#: Size of the header: three int32.
HEADER_BYTES = 3 * 4
#: Number of float64 values after the header (three channels).
N_VALUES = 3 * N_CELLS
#: Exact size of a valid file, in bytes (34,992,012).
FILE_BYTES = HEADER_BYTES + 8 * N_VALUES

_HEADER_DTYPE = np.dtype("<i4")
_VALUE_DTYPE = np.dtype("<f8")
_CHANNEL_NAMES = ("red", "green", "blue")
_ACCEPTED = "only the standard MERL grid 90 90 180 is accepted"


class MerlFormatError(GonioError, ValueError):
    """A file is not a usable MERL ``.binary`` table, or a table cannot be written as one.

    It is a :class:`ValueError` so that callers who validate user input in
    general can catch it with everything else, while code that handles
    tables can catch exactly this.  The message always starts with the file
    name, so a batch over many downloaded files says which one is bad.

    Parameters
    ----------
    path : str or os.PathLike
        The file concerned.
    problem : str
        What is wrong, in words meant for the user.

    Attributes
    ----------
    path : str
        The file concerned, as a string.
    problem : str
        The problem alone, without the file name.
    """

    def __init__(self, path, problem):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        # Keep the exception picklable (multiprocessing benchmarks send it
        # between processes) despite the two-argument constructor.
        return (type(self), (self.path, self.problem))


def _first_bad_cell(bad_flat_values):
    """Describe the first non-finite value of a flat file-order array.

    Parameters
    ----------
    bad_flat_values : ndarray of bool
        Mask over the ``3 * N_CELLS`` values in file order (channel major).

    Returns
    -------
    str
        The channel, the ``(theta_h, theta_d, phi_d)`` indices and the flat
        value index, so the user can find the value in the file.
    """
    first = int(np.flatnonzero(bad_flat_values)[0])
    channel, cell = divmod(first, N_CELLS)
    i, j, k = np.unravel_index(cell, GRID_SHAPE)
    return (
        f"first at value index {first} ({_CHANNEL_NAMES[channel]} channel, "
        f"cell theta_h={i}, theta_d={j}, phi_d={k})"
    )


def read_merl(path) -> np.ndarray:
    """Read a MERL ``.binary`` file into a reflectance table.

    The whole file is checked before it is used, because a truncated
    download or a file in another format would otherwise give a table of
    plausible-looking garbage that only shows up later as a bad
    reconstruction.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.binary`` file.

    Returns
    -------
    ndarray
        ``float64`` array of shape ``(90, 90, 180, 3)`` indexed
        ``(theta_h, theta_d, phi_d, channel)``: stored values times
        ``grid.CHANNEL_SCALE``, in 1/sr.  Unmeasured cells stay negative
        (every value is scaled, so :func:`write_merl` gives the file back).
        The array is C-contiguous and writable.

    Raises
    ------
    MerlFormatError
        If the path is missing, is a directory or not a regular file; if the
        file is shorter than the header, or than or longer than 34,992,012
        bytes; if the header dimensions are not 90 90 180; if any value
        is NaN or infinite; or if no value is >= 0 (no cell measured).
    OSError
        If the file exists but cannot be read (permissions, I/O error).
    """
    path = Path(os.fspath(path))
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        raise MerlFormatError(path, "no such file") from None
    if stat.S_ISDIR(st.st_mode):
        raise MerlFormatError(path, "is a directory, not a MERL .binary file")
    if not stat.S_ISREG(st.st_mode):
        raise MerlFormatError(path, "not a regular file (a MERL table is a plain file)")

    # Non-blocking, and checked again once open: a file swapped for a FIFO after the stat cannot hang the read.
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise MerlFormatError(path, "not a regular file (a MERL table is a plain file)")
        size = st.st_size
        if size < HEADER_BYTES:
            raise MerlFormatError(
                path,
                f"file too short: {size} bytes, shorter than the {HEADER_BYTES}-byte header "
                f"(a MERL table is {FILE_BYTES:,} bytes)",
            )
        header = np.frombuffer(f.read(HEADER_BYTES), dtype=_HEADER_DTYPE)
        dims = tuple(int(d) for d in header)
        if dims != MERL_DIMENSIONS:
            hint = ""
            if tuple(int(d) for d in header.byteswap()) == MERL_DIMENSIONS:
                hint = " (the header looks big-endian; MERL files are little-endian)"
            raise MerlFormatError(
                path,
                "header gives grid dimensions {} {} {}{}; {}".format(*dims, hint, _ACCEPTED),
            )
        if size < FILE_BYTES:
            raise MerlFormatError(
                path,
                f"file too short: {size:,} bytes, a 90 x 90 x 180 MERL table is "
                f"{FILE_BYTES:,} bytes (truncated file?)",
            )
        if size > FILE_BYTES:
            raise MerlFormatError(
                path,
                f"file too long: {size:,} bytes, a 90 x 90 x 180 MERL table is "
                f"{FILE_BYTES:,} bytes ({size - FILE_BYTES:,} bytes of trailing data)",
            )
        values = np.fromfile(f, dtype=_VALUE_DTYPE, count=N_VALUES)
    if values.size != N_VALUES:  # the file shrank while being read
        raise MerlFormatError(path, f"file too short: only {values.size:,} of {N_VALUES:,} values could be read")

    finite = np.isfinite(values)
    if not finite.all():
        bad = ~finite
        raise MerlFormatError(
            path,
            f"{int(bad.sum())} NaN or infinite values; {_first_bad_cell(bad)}",
        )

    if not (values >= 0).any():
        raise MerlFormatError(path, "no measured value: every value is negative (MERL's mark of an unmeasured "
                                    "cell), so there is nothing to render, sample or compare")

    # File order is (channel, theta_h, theta_d, phi_d); gonio's is channel last.
    table = np.empty(TABLE_SHAPE, dtype=np.float64)
    np.multiply(
        np.moveaxis(values.reshape((3,) + GRID_SHAPE), 0, -1), CHANNEL_SCALE, out=table
    )
    return table


def write_merl(path, table) -> None:
    """Write a reflectance table as a MERL ``.binary`` file, atomically.

    The file is written to a temporary file in the same folder, flushed to
    disk, and only then renamed over ``path`` (``os.replace``), so a crash,
    a full disk or an interrupt leaves either the old file or the complete
    new one, never a half-written table that would later read as
    "file too short".

    Parameters
    ----------
    path : str or os.PathLike
        Destination file; its folder must exist.  An existing file is
        replaced.
    table : array_like
        Real numbers of shape ``(90, 90, 180, 3)`` indexed ``(theta_h,
        theta_d, phi_d, channel)`` in 1/sr, negative where unmeasured.  Each
        value is divided by ``grid.CHANNEL_SCALE`` as it is (negatives
        included), which is what makes ``write_merl(p, read_merl(q))``
        reproduce ``q``.

    Raises
    ------
    MerlFormatError
        If the table is not real-valued, has another shape, holds NaN or
        infinite values (a MERL reader would propagate them into every
        rendering), or values so large that dividing by the channel scale
        overflows float64.  Nothing is written in that case.
    OSError
        If the folder does not exist or the file cannot be written; an
        existing file at ``path`` is then left untouched.
    """
    path = Path(os.fspath(path))
    arr = np.asarray(table)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise MerlFormatError(
            path, f"cannot write a table of dtype {arr.dtype}; it must hold real numbers"
        )
    if arr.shape != TABLE_SHAPE:
        raise MerlFormatError(
            path,
            f"cannot write a table of shape {arr.shape}; a MERL table has shape {TABLE_SHAPE} "
            "(theta_h, theta_d, phi_d, channel)",
        )
    bad = ~np.isfinite(arr)
    if bad.any():
        i, j, k, c = (int(n) for n in np.argwhere(bad)[0])
        raise MerlFormatError(
            path,
            f"cannot write {int(bad.sum())} NaN or infinite values; first at cell "
            f"theta_h={i}, theta_d={j}, phi_d={k}, {_CHANNEL_NAMES[c]} channel",
        )
    # File order: channel major, then (theta_h, theta_d, phi_d) in C order.
    with np.errstate(over="ignore"):
        stored = np.moveaxis(arr.astype(np.float64, copy=False), -1, 0) / CHANNEL_SCALE[:, None, None, None]
    stored = np.ascontiguousarray(stored, dtype=_VALUE_DTYPE).reshape(-1)
    overflow = ~np.isfinite(stored)
    if overflow.any():
        raise MerlFormatError(
            path,
            f"cannot write {int(overflow.sum())} values too large for float64 once divided "
            f"by the channel scale; {_first_bad_cell(overflow)}",
        )
    if path.is_dir():
        raise IsADirectoryError(21, "is a directory, cannot write a MERL table over it", str(path))

    header = np.array(MERL_DIMENSIONS, dtype=_HEADER_DTYPE)

    def write(f):
        f.write(header.tobytes())
        f.write(memoryview(stored).cast("B"))

    write_atomic(path, write)

