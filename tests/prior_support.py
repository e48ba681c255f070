"""A small learned prior for tests: 4 components trained from the three built-in materials (about 10 s)."""

from __future__ import annotations

from gonio.reconstruction.materials import BUILTIN, builtin_table
from gonio.reconstruction.prior import train_prior

NAMES = ("glossy-plastic", "rough-metal", "fabric")


def small_prior():
    """A :class:`~gonio.reconstruction.prior.Prior` of 4 components from the built-in materials (never a cached one)."""
    assert set(NAMES) == set(BUILTIN)
    return train_prior((builtin_table(n) for n in NAMES), [f"builtin/{n}" for n in NAMES], components=4)
