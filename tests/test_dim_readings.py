"""Readings at or below dark: stored as measured, with a sigma from the read noise, and counted.

A real simulator serves a black sample (every reflectance 0), so each
channel reads the dark level plus read noise: about half the channels come
out below dark.  The run completes; every reading is stored with its
(zero or negative) reflectance and a finite sigma (``read_noise / (S_ref *
cos theta_i)`` in a channel at or below dark), and the run's progress counts the readings with a
channel at or below dark.
"""

from __future__ import annotations

import numpy as np

from gonio.acquisition.engine import RunEngine
from gonio.acquisition.store import Store
from gonio.devices.base import Pose
from gonio.devices.kinematics import cos_theta_i
from gonio.reconstruction.grid import TABLE_SHAPE
from gonio.reconstruction.merl import write_merl
from gonio.reconstruction.sensor_noise import DEFAULT_READ_NOISE
from gonio.sim.launch import simulator

from run_support import TIMEOUT
from store_support import small_plan


def test_readings_below_dark_are_stored_with_their_sigma_and_counted(tmp_path):
    black = tmp_path / "black.binary"
    write_merl(black, np.zeros(TABLE_SHAPE))
    plan = small_plan(24).to_dict()
    with simulator(str(black), "--speed", "0", "--seed", "5") as (_, url), Store(tmp_path / "s.db") as store:
        run_id = store.create_run(store.add_plan(plan), url, options={"exposure_ms": 10.0})
        engine = RunEngine(store)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        progress = engine.progress(run_id)
        engine.shutdown()
        readings = store.readings(run_id)
        arrays = store.reading_arrays(run_id)
        ref = np.asarray(store.latest_calibration(run_id)["ref"]) - store.latest_calibration(run_id)["dark"]
    assert len(readings) == 24 and all(r["reflectance"] is not None for r in readings)
    rho, sigma = arrays["reflectance"], arrays["sigma"]
    assert np.isfinite(sigma).all() and (sigma > 0).all()
    assert (rho < 0).sum() > 10  # about half the channels: below dark, stored as measured
    cos = np.array([float(cos_theta_i(Pose.from_degrees(r["pose_deg"]))) for r in readings])
    read_only = DEFAULT_READ_NOISE / (ref[None, :] * cos[:, None])  # no photo-electrons: the read noise alone
    below = rho <= 0
    np.testing.assert_allclose(sigma[below], read_only[below], rtol=1e-3)
    assert (sigma[~below] >= read_only[~below]).all()  # above dark, the (noise) signal adds its shot term
    dim = int((rho.min(axis=1) <= 0).sum())
    assert dim > 12 and progress["dim_readings"] == dim and progress["saturated_readings"] == 0
