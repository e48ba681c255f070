"""The readings next to a blind region: the band a solver holds out to learn how to fill that region.

A rig's reach (or a sparse draw) leaves valid cells far from every
reading.  How to fill them cannot be checked there, but it can be checked
on the readings at the region's edge: hold them out, fill from the others,
and compare.  Both the ``fast`` solver (whether its coarse-grid fill beats
a short one, :func:`gonio.reconstruction.fast.coarse_fill`) and the
``prior`` blend (the prior's share, :mod:`gonio.reconstruction.prior_fit`)
ask that question of the same band::

    band = band_readings(cells, far_cells, width=10.0)
    if band is not None:
        held, rest = cells[band], np.delete(cells, band)
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .grid import GRID_SHAPE

__all__ = ["BAND_COARSENING", "band_readings", "coarse_blocks"]

#: Distances to the blind region are taken on a grid this many times coarser per axis (an eighth of the work).
BAND_COARSENING = 2


def coarse_blocks(flat, f=BAND_COARSENING):
    """``(coarse shape, (i, j, k))``: the grid coarser by ``f`` per axis and the blocks of ``flat`` cells."""
    i, j, k = np.unravel_index(flat, GRID_SHAPE)
    return tuple(-(-n // f) for n in GRID_SHAPE), (i // f, j // f, k // f)


def band_readings(cells, far, width, minimum=200, max_share=0.3):
    """Indices into ``cells`` of the readings within ``width`` grid steps of the ``far`` flat cells, or None.

    None where nothing is far, or where the band would hold fewer than
    ``minimum`` readings or more than ``max_share`` of them (a tiny budget:
    the blind region is everywhere, and holding out most readings tests
    nothing the full set would do).
    """
    far = np.asarray(far, dtype=np.int64)
    if far.size == 0:
        return None
    coarse, far_blocks = coarse_blocks(far)
    blocks = np.zeros(coarse, dtype=bool)
    blocks[far_blocks] = True
    to_far = BAND_COARSENING * ndimage.distance_transform_edt(~blocks)
    band = np.flatnonzero(to_far[coarse_blocks(np.asarray(cells, dtype=np.int64))[1]] <= width)
    if band.size < minimum or band.size > max_share * len(cells):
        return None
    return band
