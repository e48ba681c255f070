"""Lamp-drift correction: references interpolated in time, against a real simulator whose lamp drifts.

Two simulators of the same table without noise, one with a strongly
drifting lamp (``gonio sim --drift``), measure the same short plan with a
reference every 100 readings; the drifting run's stored reflectance
(normalised by the latest reference) and its drift-corrected reflectance
are compared with the steady run's.  The range check and its run event are
exercised through a real store.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from gonio.acquisition import online as online_module
from gonio.acquisition.drift import correct_drift, lamp_check, lamp_signal
from gonio.acquisition.engine import RunEngine
from gonio.acquisition.online import OnlineReconstruction
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.fast import FastSettings
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import write_merl
from gonio.sim.launch import simulator

from run_support import TIMEOUT, running_run

DRIFT = 1.0  # per rig hour: a few per cent of lamp between references 100 readings apart


def calibration(t, signal, exposure_ms=10.0, gain=1, dark=100.0):
    return {"time": t, "exposure_ms": exposure_ms, "gain": gain, "dark": dark,
            "ref": [dark + gain * exposure_ms * s for s in signal]}


def test_a_linear_lamp_is_corrected_exactly_between_references():
    times = np.array([0.0, 10.0, 20.0])
    lamp = lambda t: 5000.0 * (1 + 0.01 * t)  # noqa: E731
    # the third reference at another exposure: signals are compared per unit of exposure
    calibrations = [calibration(0.0, [lamp(0)] * 3), calibration(10.0, [lamp(10)] * 3),
                    calibration(20.0, [lamp(20)] * 3, exposure_ms=20.0, gain=2)]
    t = np.array([1.0, 5.0, 9.9, 12.0, 19.0, 25.0])
    used = np.array([lamp(0), lamp(0), lamp(0), lamp(10), lamp(10), lamp(20)])
    rho = 0.3
    stored = (rho * lamp(t) / used)[:, None] * np.ones(3)  # normalised by the latest reference
    arrays = {"reflectance": stored, "time": t, "sigma": 0.01 * stored}
    corrected, sigma = correct_drift(arrays, calibrations)
    # between references exact; after the last one the last reference stands (no extrapolation)
    np.testing.assert_allclose(corrected[:5], rho, rtol=1e-12)
    assert corrected[5, 0] == pytest.approx(stored[5, 0])
    np.testing.assert_allclose(sigma, 0.01 * corrected, rtol=1e-12)
    assert times.size == 3
    # one reference or none: nothing to interpolate, values unchanged
    same, none = correct_drift(arrays | {"sigma": None}, calibrations[:1])
    np.testing.assert_array_equal(same, stored) and none is None


def test_the_lamp_check_flags_a_jump_or_a_large_drift_never_a_steady_lamp():
    steady = [calibration(float(i), [5000 * (1 + 0.001 * i)] * 3) for i in range(20)]
    assert lamp_check(steady) is None and lamp_check(steady[:1]) is None
    jump = steady[:10] + [calibration(10.0, [6000.0, 5000.0, 5000.0])]
    problem = lamp_check(jump)
    assert problem["max_step"] > 0.15 and "between two references" in problem["message"]
    slow = [calibration(float(i), [5000 * (1 + 0.04 * i)] * 3) for i in range(20)]
    problem = lamp_check(slow)
    assert problem["total"] > 0.5 and "first reference" in problem["message"]
    assert "between two references" not in problem["message"]


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    path = tmp_path_factory.mktemp("material") / "glossy-plastic.binary"
    write_merl(path, builtin_table("glossy-plastic"))
    return path


def measure(url, plan, path):
    with Store(path) as store:
        run_id = store.create_run(store.add_plan(plan), url)
        engine = RunEngine(store, rig=RigModel.default(), reference_every=100)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        return store.reading_arrays(run_id), store.calibrations(run_id)


def test_interpolated_references_beat_the_latest_reference_on_a_drifting_simulator(material, tmp_path):
    plan = make_plan(0.005, seed=1, rig=RigModel.default()).to_dict()
    plan["entries"] = plan["entries"][:1200]
    with simulator(str(material), "--speed", "0", "--no-noise") as (_, steady_url), \
            simulator(str(material), "--speed", "0", "--no-noise", "--drift", str(DRIFT)) as (_, drift_url):
        steady, _ = measure(steady_url, plan, tmp_path / "steady.sqlite")
        drifting, calibrations = measure(drift_url, plan, tmp_path / "drift.sqlite")
    assert len(calibrations) >= 12
    np.testing.assert_array_equal(steady["entries"], drifting["entries"])
    _, lamp = lamp_signal(calibrations)                   # per ms: each reference is exposed to half full well
    assert lamp[-1, 0] / lamp[0, 0] - 1 > 0.02  # the lamp did drift
    truth = steady["reflectance"]
    corrected, _ = correct_drift(drifting, calibrations)
    assert np.isfinite(corrected).all()
    # readings between the first and the last reference (after the last one nothing can be interpolated)
    inside = drifting["time"] < calibrations[-1]["time"]
    before = np.abs(drifting["reflectance"][inside] / truth[inside] - 1)
    after = np.abs(corrected[inside] / truth[inside] - 1)
    print(f"\nrelative error: latest reference {before.mean():.2e} (max {before.max():.2e}), "
          f"interpolated {after.mean():.2e} (max {after.max():.2e})")
    assert after.mean() < 0.3 * before.mean() and after.max() < before.max()


def test_a_lamp_out_of_range_is_a_run_event_and_the_table_stays_finite(tmp_path, monkeypatch):
    monkeypatch.setattr(online_module, "PREVIEW_SETTINGS", FastSettings(iterations=4))
    plan = make_plan(0.005, seed=1).to_dict()
    flat = builtin_table("glossy-plastic").reshape(-1, 3)
    with Store(tmp_path / "runs.sqlite") as store:
        run_id = running_run(store, plan)
        t0 = time.time()
        store.add_calibration(run_id, 10.0, 1, [50100.0] * 3, 100.0, time=t0)
        store.add_calibration(run_id, 10.0, 1, [80100.0] * 3, 100.0, time=t0 + 10)  # +60 %
        rows = [(e["entry"], int(e["cell"]), list(e["pose_deg"]), [1000.0] * 3, 10.0, 1e6, 100.0, 1, 0,
                 t0 + 10 * i / 400, [float(x) for x in flat[int(e["cell"])]])
                for i, e in enumerate(plan["entries"][:400])]
        store.add_readings(run_id, rows)
        online = OnlineReconstruction(store, run_id, every=100, one_core=False)
        record = online.update()
        online.update()
        lamp = [e["data"] for e in store.events(run_id) if e["kind"] == "lamp"]
        assert len(lamp) == 1 and "drifted out of range" in lamp[0]["message"]  # once, not per version
        assert np.isfinite(online.estimate).all() and record["estimated_render_psnr"] > 0
