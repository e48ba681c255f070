"""A run's readings as files: CSV, or NumPy ``.npz``.

The files are written atomically (a reader never sees half a file); the API
service and ``gonio`` call them through :meth:`Store.export_csv` and
:meth:`Store.export_npz`::

    from gonio.acquisition.store import Store

    with Store("gonio.db") as store:
        store.export_csv(run_id, "run.csv")     # export_csv(store, run_id, "run.csv")
        store.export_npz(run_id, "run.npz")     # export_npz(store, run_id, "run.npz")
"""

from __future__ import annotations

import csv
import io

import numpy as np

from ...files import write_atomic
from .rows import READING_COLUMNS, reading_arrays

__all__ = ["export_csv", "export_npz"]


def export_csv(store, run_id, path):
    """Write run ``run_id``'s readings in ``store`` to a CSV file (atomically), one row per reading in id order.

    Columns: ``id, run_id, entry, cell, la, le, sa, se`` (degrees), ``r, g, b`` (raw counts), ``dark,
    full_well, exposure_ms, gain, flags, time, reflectance_r, reflectance_g, reflectance_b`` (empty when
    not calibrated), ``sigma_r, sigma_g, sigma_b`` (the reflectance's standard deviation; empty when
    unknown or not calibrated); numbers written exactly (shortest round-tripping text).
    """
    _, rows = store.reading_rows(run_id)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(READING_COLUMNS)
    for row in rows:
        writer.writerow(["" if v is None else repr(v) if isinstance(v, float) else v for v in row])
    write_atomic(path, buffer.getvalue())


def export_npz(store, run_id, path):
    """Write run ``run_id``'s readings in ``store`` to a NumPy ``.npz`` file (atomically).

    Arrays as :meth:`Store.reading_arrays <gonio.acquisition.store.Store.reading_arrays>` (``sigma`` the
    reflectance's standard deviation, NaN where unknown), plus ``run_id``
    and ``plan_id`` (0-d).
    """
    plan_id, rows = store.reading_rows(run_id)  # checks run_id: an int (or numpy integer) >= 1
    arrays = reading_arrays(rows)
    arrays["run_id"] = np.array(int(run_id))
    arrays["plan_id"] = np.array(plan_id)
    write_atomic(path, lambda f: np.savez(f, **arrays))
