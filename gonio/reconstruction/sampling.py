"""Which cells to measure: an exact number of valid cells, spread over blocks.

The seed paper draws "random samples per block" so that no region of the
grid is left empty by chance.  We keep that, but make the total exact
(``round(rate * n_valid)``, the count the evaluation protocol compares):
each block gets its share of the total in proportion to its valid cells,
rounded by largest remainder, and its cells are drawn uniformly without
replacement inside the block.
"""

from __future__ import annotations

import numpy as np

from .grid import GRID_SHAPE

DEFAULT_BLOCK = (10, 10, 10)


def parse_block(text):
    """``"10x10x20"`` -> ``(10, 10, 20)``; the error names what is accepted.

    Each side is at most the grid's size on its axis (90 x 90 x 180): a
    larger block is the whole axis, and a side of 2**70 would not fit the
    arrays it indexes.
    """
    parts = str(text).lower().split("x")
    try:
        block = tuple(int(part) for part in parts if len(part) <= 40)
    except ValueError:
        block = ()
    if len(block) != 3 or len(parts) != 3 or min(block) < 1:
        raise ValueError(f"block {_shown(text)} is not three positive integers like 10x10x10")
    return check_block(block)


def check_block(block):
    """``block`` as a tuple of three ints in ``1..GRID_SHAPE``; a ValueError naming what is accepted otherwise."""
    given = block
    try:
        block = tuple(int(b) for b in block)
    except (TypeError, ValueError, OverflowError):
        block = ()
    if len(block) != 3 or any(not 1 <= b <= n for b, n in zip(block, GRID_SHAPE)):
        raise ValueError(f"block {_shown(given)} is not three integers of at most the grid's "
                         f"{'x'.join(map(str, GRID_SHAPE))} (each >= 1), e.g. 10x10x10")
    return block


def _shown(value):
    text = "x".join(map(str, value)) if isinstance(value, (tuple, list)) and value else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def percent(rate) -> str:
    """A sampling rate as people read it: ``0.025`` -> ``"2.5 %"``."""
    return f"{rate * 100:g} %"


def _block_ids(block):
    """Block number of every grid cell, in C order over ``GRID_SHAPE``."""
    axes = [np.arange(n) // b for n, b in zip(GRID_SHAPE, block)]
    counts = [int(a[-1]) + 1 for a in axes]
    ids = (axes[0][:, None, None] * counts[1] + axes[1][None, :, None]) * counts[2] + axes[2][None, None, :]
    return ids.ravel(), int(np.prod(counts))


def sample_cells(valid, rate, seed=0, block=DEFAULT_BLOCK):
    """Flat indices (sorted, C order over ``GRID_SHAPE``) of the cells to measure.

    Parameters
    ----------
    valid : bool array of ``GRID_SHAPE``
        Cells that can be measured (both directions above the horizon).
    rate : float
        Fraction of the valid cells, in (0, 1].
    seed : int
        Seed of the random draw; the same seed gives the same cells.
    block : tuple of 3 ints
        Block shape over (theta_h, theta_d, phi_d); edge blocks may be smaller.
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != GRID_SHAPE:
        raise ValueError(f"valid mask has shape {valid.shape}, expected {GRID_SHAPE}")
    if not 0 < rate <= 1:
        raise ValueError(f"rate {rate} is outside (0, 1]")
    block = check_block(block)
    rng = np.random.default_rng(seed)
    candidates = np.flatnonzero(valid.ravel())
    total = int(round(rate * candidates.size))
    ids, n_blocks = _block_ids(block)
    ids = ids[candidates]
    per_block = np.bincount(ids, minlength=n_blocks)
    share = per_block * (total / candidates.size)
    quota = np.floor(share).astype(int)
    short = total - quota.sum()
    if short:
        # Largest remainder first; ties broken at random so no block is favoured.
        remainder = share - quota
        order = np.lexsort((rng.random(n_blocks), -remainder))
        quota[order[:short]] += 1
    shuffled = rng.permutation(candidates.size)
    grouped = shuffled[np.argsort(ids[shuffled], kind="stable")]
    starts = np.concatenate(([0], np.cumsum(per_block)[:-1]))
    rank = np.arange(candidates.size) - starts[ids[grouped]]
    chosen = grouped[rank < quota[ids[grouped]]]
    return np.sort(candidates[chosen])
