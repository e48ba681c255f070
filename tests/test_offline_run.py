"""A run's readings made in-process (gonio/acquisition/offline_run.py) against a real run on the simulator process.

The claim of the module is exact: walking a plan through the simulator's
sensor and the run's exposure policy gives the readings a run of that plan
on ``gonio sim --speed 0 --seed SEED`` stores, reading for reading.  So a
real run (the engine over the serial protocol into SQLite) is compared value
for value, on a bright material (the built-in glossy plastic 20 times
brighter, so its peak saturates: quarter re-measures, and its tails are dark:
pre-exposures and longer re-measures), over enough entries for two fresh
lamp references.
"""

from __future__ import annotations

import numpy as np
import pytest

from gonio.acquisition.engine import RunEngine
from gonio.acquisition.offline_run import PlannedReadings, offline_readings
from gonio.acquisition.plan import Plan
from gonio.acquisition.planner import make_plan
from gonio.acquisition.store import Store
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.merl import read_merl, write_merl
from gonio.sim.launch import start_simulator, stop_simulator

from cli_support import assert_one_line_error, run_gonio, strict_json
from run_support import TIMEOUT

N = 1200
SIM_SEED = 5


@pytest.fixture(scope="module")
def bright(tmp_path_factory):
    """The path of the bright material's MERL table."""
    path = tmp_path_factory.mktemp("material") / "bright-plastic.binary"
    write_merl(path, builtin_table("glossy-plastic") * 20)
    return path


@pytest.fixture
def sim(bright):
    """A fresh simulator: its noise stream starts at the seed (a second run on one would continue it)."""
    proc, url = start_simulator(str(bright), "--speed", "0", "--seed", str(SIM_SEED))
    try:
        yield url
    finally:
        stop_simulator(proc)


def _cut(plan, n=N):
    data = plan.to_dict()
    data["entries"] = data["entries"][:n]
    return data


def _run(tmp_path, plan_dict, url, options=None):
    with Store(tmp_path / "run.sqlite") as store:
        run_id = store.create_run(store.add_plan(plan_dict), url, options=options)
        engine = RunEngine(store)
        engine.start(run_id)
        assert engine.wait(run_id, TIMEOUT) == "completed"
        events = store.events(run_id)
        return store.reading_arrays(run_id), [e["data"] for e in events if e["kind"] == "exposure"][0], \
            sum(e["kind"] == "calibration" for e in events)


@pytest.mark.parametrize("exposure, options", [("auto", None), ("auto", {"exposure": 7.5}), (10.0, None)])
def test_offline_readings_are_the_stored_readings_of_a_run_on_the_simulator(tmp_path, bright, sim, exposure,
                                                                           options):
    plan_dict = _cut(make_plan(0.01, seed=1, rig=RigModel.default(), exposure=exposure))
    stored, event, calibrations = _run(tmp_path, plan_dict, sim, options)
    offline = offline_readings(read_merl(bright), Plan.from_dict(plan_dict), seed=SIM_SEED, options=options)
    order = np.argsort(stored["entries"])
    assert calibrations == 3                                  # the start and every 500 readings
    assert np.array_equal(stored["cells"][order], offline.cells)
    assert np.array_equal(stored["exposure_ms"][order], offline.exposure_ms)
    np.testing.assert_array_equal(stored["reflectance"][order], offline.values)  # NaN where saturated, alike
    np.testing.assert_array_equal(stored["sigma"][order], offline.sigma)
    for key in ("pre", "remeasured_dark", "remeasured_saturated", "exposures", "exposure_seconds"):
        assert event[key] == offline.counters[key], key
    counters = offline.counters
    if exposure == "auto" and options is None:
        assert counters["pre"] > 0 and counters["remeasured_saturated"] > 0 and counters["remeasured_dark"] > 0
        assert len(set(offline.exposure_ms)) > 20             # exposures chosen entry by entry
    else:
        assert counters["exposures"] > N                      # saturated readings taken again, shorter
    cells, values, sigma = offline.usable()
    assert np.all(np.diff(cells) > 0) and np.isfinite(values).all() and np.all(sigma > 0)


def test_another_noise_seed_gives_other_readings_of_the_same_plan():
    plan = Plan.from_dict(_cut(make_plan(0.01, seed=1), 200))
    table = builtin_table("glossy-plastic")
    a, b = offline_readings(table, plan, seed=0), offline_readings(table, plan, seed=1)
    assert np.array_equal(a.cells, b.cells)
    finite = np.isfinite(a.values) & np.isfinite(b.values)
    assert not np.array_equal(a.values[finite], b.values[finite])
    exact = offline_readings(table, plan, noise=False)
    ok = np.isfinite(exact.values).all(axis=1)
    truth = table.reshape(-1, 3)[exact.cells[ok]]
    np.testing.assert_allclose(exact.values[ok], truth, rtol=1e-9, atol=1e-12)


def test_planned_readings_refuse_a_plan_that_is_not_the_trials_draw():
    plan = make_plan(0.01, seed=1)
    readings = PlannedReadings(builtin_table("fabric"), plan)
    with pytest.raises(ValueError, match="not among the trial's sampled cells"):
        readings(plan.cells[: plan.cells.size // 2])


def test_trial_with_the_runs_exposure_policy_spends_the_plans_budget(tmp_path):
    plan = strict_json(run_gonio("plan", "--rate", "0.01", "-o", tmp_path / "plan.json", "--json").stdout)
    result = run_gonio("trial", "--builtin", "fabric", "--rate", "0.01", "--method", "fast", "--sensor", "default",
                       "--exposure", "auto", "--json")
    assert result.returncode == 0, result.stderr
    record = strict_json(result.stdout)
    assert record["exposure"] == "auto" and record["weighted"] is True
    assert record["samples"] == plan["counts"]["planned"]      # the plan's cells, the rig's reach only
    assert 0.5 < record["measured_share"] < 1
    hours = plan["estimated_seconds"] / 3600
    assert 0.9 * hours < record["rig_hours"] <= hours         # the budget is a bound, and is spent
    assert record["exposures"]["exposures"] >= record["samples"]
    assert record["render_psnr"] > 40


@pytest.mark.parametrize("flags, words", [
    (["--exposure", "10", "--exposure-budget", "2"], "--exposure-budget is for --exposure auto"),
    (["--exposure", "ideal", "--exposure-target", "0.3"], "--exposure-target is for --exposure auto"),
    (["--exposure", "auto", "--rig", "default", "--reachable-only", "--exposure-budget", "0.1"], "exposure budget"),
])
def test_policy_flag_errors_are_one_line(flags, words):
    assert_one_line_error(run_gonio("trial", "--builtin", "fabric", "--rate", "0.01", "--sensor", "default", *flags),
                          words)
