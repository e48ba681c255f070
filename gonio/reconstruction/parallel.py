"""How the ``fast`` solver uses the machine's cores: a thread cap, the parallel DCT pair and a row pool.

The solver's time goes to two orthonormal 3-D DCTs per iteration (scipy's
``workers`` run them on every core) and to memory-bound elementwise passes
between them, which :class:`RowPool` spreads over bands of theta_h rows
(numpy releases the GIL in its loops).  Both use :func:`workers` threads:
the cores this process may run on, at most 8, and at most
``GONIO_THREADS`` (:data:`THREADS_VAR`) where that is set, e.g. 1 in each
worker process of a cluster that runs one task per core::

    with RowPool() as rows:
        coef = dct(table)                  # in place for contiguous float32
        rows.map(pass_over_rows, coef)     # pass_over_rows(band_slice, coef)
        table = idct(coef)
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.fft

from .grid import GRID_SHAPE

__all__ = ["THREADS_VAR", "RowPool", "dct", "idct", "workers"]

#: Environment variable capping the solver's threads (e.g. 1 in each worker process of a cluster).
THREADS_VAR = "GONIO_THREADS"
#: The transformed axes of a ``(channels, *GRID_SHAPE)`` table.
_AXES = (1, 2, 3)


def workers() -> int:
    """Threads the solver uses: the usable cores, at most 8 and at most ``$GONIO_THREADS`` (if a positive integer)."""
    cap = os.environ.get(THREADS_VAR, "")
    cap = int(cap) if cap.isdigit() and int(cap) > 0 else 8
    return max(1, min(len(os.sched_getaffinity(0)), 8, cap))


def dct(x):
    """Orthonormal DCT-II over the grid axes of ``(channels, *grid)`` ``x``, in place where scipy can."""
    return scipy.fft.dctn(x, axes=_AXES, norm="ortho", workers=workers(), overwrite_x=True)


def idct(c):
    """The inverse of :func:`dct`, in place where scipy can."""
    return scipy.fft.idctn(c, axes=_AXES, norm="ortho", workers=workers(), overwrite_x=True)


class RowPool:
    """Runs an in-place elementwise pass on bands of theta_h rows in parallel.

    numpy releases the GIL in its loops, so the memory-bound passes between
    the transforms (a third of the solver's time in one thread) use every
    core as the transforms already do.  ``map(function, *args)`` calls
    ``function(rows, *args)`` once per band (``rows`` a slice of the first
    grid axis) and returns when all are done.
    """

    def __init__(self, rows=GRID_SHAPE[0]):
        count = workers()
        edges = np.linspace(0, rows, count + 1).round().astype(int)
        self._bands = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
        self._pool = ThreadPoolExecutor(count) if count > 1 else None

    def map(self, function, *args):
        if self._pool is None:
            function(self._bands[0], *args)
            return
        for done in [self._pool.submit(function, band, *args) for band in self._bands]:
            done.result()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown()
