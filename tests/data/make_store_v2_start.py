"""Writes ``store_v2_start.sql``: a small store made by the version 2 store code, dumped as SQL text.

Run at a commit whose store writes schema version 2 (it refuses otherwise),
from the repository's root::

    PYTHONPATH=$PWD python tests/data/make_store_v2_start.py

The store holds two plans, four runs (completed, interrupted, paused,
created), readings with and without reflectance (counts drawn from the
simulator's sensor model with a seeded generator, reflectance by
:func:`gonio.devices.calibration.reflectance` as the run loop computes it),
two calibrations, run and service events and a device of each kind.
``tests/test_store_migration.py`` opens it with today's code.
"""

from __future__ import annotations

import sqlite3
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))

from gonio.acquisition.store import SCHEMA_VERSION, Store  # noqa: E402
from gonio.devices.base import Flag, Pose, Reading  # noqa: E402
from gonio.devices.calibration import Calibration, reflectance  # noqa: E402
from gonio.devices.kinematics import cos_theta_i  # noqa: E402

from store_support import small_plan  # noqa: E402

T0 = 1_760_000_000.0


def _counts(rng, signal):
    return tuple(float(np.clip(100.0 + s + np.sqrt(s + 25.0) * rng.standard_normal(), 0, 1e6)) for s in signal)


def main():
    if SCHEMA_VERSION != 2:
        sys.exit(f"this gonio writes schema version {SCHEMA_VERSION}; run this at a version 2 commit")
    rng = np.random.default_rng(12)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "v2.db"
        with Store(path) as store:
            plan = small_plan(8)
            plan_a = store.add_plan(plan)
            plan_b = store.add_plan(small_plan(4))
            store.add_device("port", {"url": "socket://127.0.0.1:7777"})
            store.add_device("simulator", {"material": "fabric", "noise": True, "speed": 0})
            store.add_event(None, "service", {"started": True})
            runs = [store.create_run(plan_a, "sim:glossy-plastic", reference="glossy-plastic",
                                     options={"exposure_ms": 10.0}),
                    store.create_run(plan_a, "socket://127.0.0.1:7777", options={"exposure_ms": 20.0}),
                    store.create_run(plan_b, "sim:fabric", reference="fabric", options={}),
                    store.create_run(plan_b, "sim:fabric")]
            for run_id, n, end in ((runs[0], 8, "completed"), (runs[1], 5, "interrupted"), (runs[2], 2, "paused")):
                store.set_state(run_id, "running")
                exposure = store.get_run(run_id)["options"].get("exposure_ms", 10.0)
                ref = Reading(_counts(rng, [5000.0 * exposure] * 3), 100.0, 1e6, exposure, 1, Flag(0),
                              T0 + run_id * 1000)
                calibration = Calibration(ref)
                store.add_calibration(run_id, exposure, 1, list(ref.counts), 100.0, time=ref.time)
                store.add_event(run_id, "calibration", {"exposure_ms": exposure, "counts": list(ref.counts)})
                p = small_plan(8 if run_id != runs[2] else 4)
                rows = []
                for i in range(n):
                    pose_deg = [float(x) for x in p.poses_deg[i]]
                    cos = float(cos_theta_i(Pose.from_degrees(pose_deg)))
                    rho = rng.uniform(0.005, 0.6, 3)
                    saturated = i == 3
                    if saturated:
                        counts, flags = (1e6, 812345.0, 1e6), Flag.SATURATED
                    else:
                        counts, flags = _counts(rng, 5000.0 * exposure * cos * rho), Flag(0)
                    reading = Reading(counts, 100.0, 1e6, exposure, 1, flags, T0 + run_id * 1000 + i)
                    value = None if saturated else [float(x) for x in reflectance(reading, calibration, cos,
                                                                                  rescale=True)]
                    rows.append((int(p.entry_ids[i]), int(p.cells[i]), pose_deg, list(counts), 100.0, 1e6,
                                 exposure, 1, int(flags), reading.time, value))
                store.add_readings(run_id, rows)
                store.add_event(run_id, "progress", {"done": n})
                if end == "paused":
                    store.set_state(run_id, "paused", reason="operator")
                else:
                    store.set_state(run_id, end, reason=None if end == "completed" else "the service stopped")
        conn = sqlite3.connect(path)
        text = "\n".join(conn.iterdump()) + "\n"
        conn.close()
    (HERE / "store_v2_start.sql").write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()
