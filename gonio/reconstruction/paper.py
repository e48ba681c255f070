"""The seed paper's reconstructor, kept as our honest baseline.

Seylan, Ergun and Öztürk recover an isotropic BRDF block by block: the log
table is cut into sub-blocks, and in each block the DCT coefficients are
found by basis-pursuit denoising (SPGL1) from the cells measured in that
block, one colour channel at a time; the block is the inverse DCT of the
coefficients, and the table is exponentiated.  Nothing is shared between
blocks or channels, so a block with few samples is recovered poorly, and a
block with none is left at the channel's mean.  We reproduce that, with the
block shape as a parameter (see :data:`DEFAULT_PAPER_BLOCK`).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np
import spgl1
from threadpoolctl import threadpool_limits

from .grid import GRID_SHAPE
from .transforms import inverse_dct_basis

#: The block shape that serves the baseline best: larger blocks share samples
#: over more cells, up to 15^3; 18^3 was worse again on both materials tried
#: (``gonio bench paper-blocks`` on dark-red-paint and chrome-steel at 5 %,
#: see benchmarks/results/paper_blocks.md).
DEFAULT_PAPER_BLOCK = (15, 15, 15)

#: Relative residual allowed to SPGL1 with noise-free samples (basis pursuit
#: would be exact; a small slack keeps SPGL1 from iterating on round-off).
NOISE_FREE_SLACK = 1e-3

SPGL1_ITERATIONS = 300


def _blocks(shape, block):
    for h in range(0, shape[0], block[0]):
        for d in range(0, shape[1], block[1]):
            for p in range(0, shape[2], block[2]):
                yield (slice(h, min(h + block[0], shape[0])),
                       slice(d, min(d + block[1], shape[1])),
                       slice(p, min(p + block[2], shape[2])))


def _one_blas_thread():
    # Each worker solves small dense problems; a multi-threaded BLAS in every
    # worker oversubscribes the cores and made the baseline 2.7x slower.
    threadpool_limits(1)


def _solve_slab(measured, logs, fallback, noise, block):
    """Recover one slab of whole blocks (a run of theta_h block rows)."""
    out = np.empty(logs.shape, dtype=float)
    for where in _blocks(measured.shape, block):
        shape = measured[where].shape
        rows = np.flatnonzero(measured[where].ravel())
        if rows.size == 0:
            for c in range(logs.shape[0]):
                out[c][where] = fallback[c]
            continue
        basis = inverse_dct_basis(shape)
        sensing = basis[rows]
        for c in range(logs.shape[0]):
            b = logs[c][where].ravel()[rows]
            sigma = max(noise * np.sqrt(rows.size), NOISE_FREE_SLACK * np.linalg.norm(b))
            x, *_ = spgl1.spg_bpdn(sensing, b, sigma, iter_lim=SPGL1_ITERATIONS, verbosity=0)
            out[c][where] = (basis @ x).reshape(shape)
    return out


def reconstruct_paper_log(measured, logs, noise=0.0, block=DEFAULT_PAPER_BLOCK, progress=None,
                          processes=None):
    """Log table ``(3, *GRID_SHAPE)`` recovered block by block with SPGL1.

    Parameters
    ----------
    measured : bool array of ``GRID_SHAPE``
        The measured cells.
    logs : float array ``(3, *GRID_SHAPE)``
        Log values, read only where ``measured``.
    noise : float
        Standard deviation of the noise in the log domain; the residual
        bound of each block's BPDN problem is ``noise * sqrt(m)``.
    block : tuple of 3 ints
    progress : callable, optional
        Called with the number of theta_h block rows done.
    processes : int, optional
        Worker processes (default: the CPUs available).  Blocks are
        independent, so the baseline gets the same cores as ``fast``: the
        speed comparison is then of algorithms, not of parallelism.
    """
    logs = np.asarray(logs, dtype=float)
    fallback = np.array([logs[c][measured].mean() for c in range(logs.shape[0])])
    slabs = [slice(h, min(h + block[0], GRID_SHAPE[0])) for h in range(0, GRID_SHAPE[0], block[0])]
    processes = processes or len(os.sched_getaffinity(0))
    out = np.empty(logs.shape, dtype=float)
    with ProcessPoolExecutor(max_workers=processes, initializer=_one_blas_thread) as pool:
        futures = {pool.submit(_solve_slab, measured[s], logs[:, s], fallback, noise, block): s
                   for s in slabs}
        for n_done, future in enumerate(as_completed(futures), start=1):
            out[:, futures[future]] = future.result()
            if progress is not None:
                progress(n_done)
    return out


def block_count(block=DEFAULT_PAPER_BLOCK):
    """How many progress steps :func:`reconstruct_paper_log` reports (theta_h block rows)."""
    return -(-GRID_SHAPE[0] // block[0])
