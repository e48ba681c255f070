"""One way to make results JSON-safe: JSON has no infinity, NaN or numpy scalar.

A perfect reconstruction has an infinite PSNR, and numpy hands back its own
scalar types; :func:`jsonable` turns both into what ``json.dumps(...,
allow_nan=False)`` accepts, for the CLI's ``--json``, the API's bodies, the
event log and the benchmark reports alike::

    json.dumps(jsonable({"render_psnr": math.inf, "n": np.int64(3)}), allow_nan=False)
    # '{"render_psnr": null, "n": 3}'
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["jsonable"]


def jsonable(value):
    """A copy of ``value`` with non-finite floats as ``None`` and numpy scalars as Python numbers.

    Dicts, lists and tuples are walked (tuples become lists); anything else is
    returned as it is.
    """
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
