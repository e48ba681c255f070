"""Make ``store_v2.sql``: a small store written by the version 2 schema, as SQL text.

Run once, at the commit that introduced the file (``python tests/data/make_store_v2.py``);
``tests/test_store_schema.py`` rebuilds the file from the dump and checks that
today's gonio opens it unchanged.  ``store_v2_run1.csv`` is run 1 exported by that commit.
"""

from __future__ import annotations

import sqlite3
import tempfile
from pathlib import Path

import numpy as np

from gonio.acquisition.plan import Plan, _checked_degrees
from gonio.acquisition.store import Store
from gonio.devices.geometry import RigModel

HERE = Path(__file__).parent


def small_plan(n=4):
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
                entry_ids=np.arange(n, dtype=np.int64) * 2 + 5, cells=cells.astype(np.int64), poses_deg=deg,
                created="2025-01-01T00:00:00+00:00")


def main():
    plan = small_plan()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "v2.db"
        with Store(path) as store:
            plan_id = store.add_plan(plan)
            store.add_device("port", {"url": "socket://127.0.0.1:7777"})
            store.add_device("simulator", {"material": "glossy-plastic", "noise": True, "speed": 0})
            run = store.create_run(plan_id, "sim:glossy-plastic", reference="glossy-plastic",
                                   options={"exposure_ms": 10})
            store.set_state(run, "running")
            store.add_calibration(run, 10.0, 1, (5e5, 5.1e5, 5.2e5), 100.0, time=1_700_000_000.0)
            for i in range(3):
                store.add_reading(run, int(plan.entry_ids[i]), int(plan.cells[i]), list(plan.poses_deg[i]),
                                  (1000.0 + i, 2000.0 + i, 3000.0 + i), 100.0, 1e6, 10.0, 1, i,
                                  1_700_000_000.5 + i, None if i == 1 else (0.1 * i, 0.2, 1 / 3))
            store.add_event(run, "progress", {"done": 3})
            store.add_event(None, "service", {"started": True})
            paused = store.create_run(plan_id, "socket://127.0.0.1:7777")
            store.set_state(paused, "running")
            store.set_state(paused, "paused", reason="operator")
            store.create_run(plan_id, "sim:fabric")
            store.mark_interrupted()  # run 1: running -> interrupted
            store.export_csv(run, HERE / "store_v2_run1.csv")
        conn = sqlite3.connect(path)
        (HERE / "store_v2.sql").write_text("\n".join(conn.iterdump()) + "\n", encoding="utf-8")
        conn.close()


if __name__ == "__main__":
    main()
