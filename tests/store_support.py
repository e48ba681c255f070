"""Helpers of the store tests: a small valid plan, a store in a temporary folder, reading arguments.

The fixtures ``plan`` and ``store`` are imported by the test modules that use them; ``small_plan`` makes
a plan of another length.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from gonio.acquisition.plan import Plan
from gonio.acquisition.planner import _checked_degrees
from gonio.acquisition.store import Store
from gonio.devices.rig_model import RigModel

N_ENTRIES = 60

#: Test data: ``store_v2.sql``, a store written by the version 2 schema (see ``test_store_schema.py``), and
#: ``store_v2_start.sql``, one made by the version 2 code itself (see ``test_store_migration.py``).
DATA = Path(__file__).parent / "data"

#: The arguments of ``Store.add_reading`` after the run id, in order.
ARG_ORDER = ("entry", "cell", "pose_deg", "counts", "dark", "full_well", "exposure_ms", "gain", "flags", "time",
             "reflectance")


def small_plan(n=N_ENTRIES):
    """A small valid plan of ``n`` entries, built directly (no full-grid estimate needed)."""
    rig = RigModel.default()
    candidates = np.arange(500_000, 560_000, 37)
    poses, ok = rig.poses_for_cells(candidates)
    cells, poses = candidates[ok][:n], poses[ok][:n]
    deg, kept = _checked_degrees(rig, cells, poses)
    assert kept.all()
    return Plan(rate=0.05, seed=0, block=(10, 10, 10), rig=rig.as_dict(), exposure_ms=10.0, readout_ms=50.0,
                counts={"valid": 1_111_432, "sampled": n, "planned": n, "unreachable": 0},
                estimated_seconds=100.0, full_grid_seconds=1e5,
                travel_saved={"random_order_seconds": 200.0, "planned_seconds": 90.0, "seconds": 110.0,
                              "fraction": 0.55},
                entry_ids=np.arange(n, dtype=np.int64) * 2 + 5,  # identities need not be 0..n-1
                cells=cells.astype(np.int64), poses_deg=deg, created="2025-01-01T00:00:00+00:00")


@pytest.fixture(scope="module")
def plan():
    """:func:`small_plan` of :data:`N_ENTRIES` entries."""
    return small_plan()


@pytest.fixture()
def store(tmp_path):
    with Store(tmp_path / "gonio.db") as s:
        yield s


def reading_args(plan, i, **overrides):
    """Keyword arguments of ``add_reading`` for plan entry ``i``."""
    args = dict(entry=int(plan.entry_ids[i]), cell=int(plan.cells[i]), pose_deg=list(plan.poses_deg[i]),
                counts=(1000.0 + i, 2000.0 + i, 3000.0 + i), dark=100.0, full_well=1e6, exposure_ms=10.0, gain=1,
                flags=0, time=1_700_000_000.0 + i, reflectance=(0.1 * i, 0.2, 0.3))
    args.update(overrides)
    return args


def reading_tuple(plan, i, **overrides):
    """``reading_args`` as a tuple, as ``add_readings`` takes it."""
    args = reading_args(plan, i, **overrides)
    return tuple(args[name] for name in ARG_ORDER)


def running_run(store, plan):
    """A new run of ``plan`` in ``store``, started."""
    run_id = store.create_run(store.add_plan(plan), "sim:glossy-plastic", reference="glossy-plastic",
                              options={"exposure_ms": 10})
    store.set_state(run_id, "running")
    return run_id


def v2_file(path):
    """``path``, made the store of ``data/store_v2.sql``."""
    conn = sqlite3.connect(path)
    conn.executescript((DATA / "store_v2.sql").read_text(encoding="utf-8"))
    conn.close()
    return path


def v2_start_file(path):
    """``path``, made the store of ``data/store_v2_start.sql`` (schema version 2, as that code wrote it)."""
    conn = sqlite3.connect(path)
    conn.executescript((DATA / "store_v2_start.sql").read_text(encoding="utf-8"))
    conn.close()
    return path
