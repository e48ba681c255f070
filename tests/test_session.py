"""The acquire and demo sessions (gonio/acquisition/session.py, gonio/acquisition/demo.py) called as a library."""

from __future__ import annotations

import pytest

from gonio.acquisition.demo import DemoResult, demo_report, material_name
from gonio.acquisition.planner import make_plan
from gonio.acquisition.session import AcquireSession, SessionError, acquire
from gonio.acquisition.store import NotFound, Store
from gonio.errors import GonioError
from gonio.reconstruction.materials import UnknownMaterial, material_table
from gonio.sim.launch import simulator


@pytest.fixture
def store(tmp_path):
    store = Store(tmp_path / "store.sqlite")
    yield store
    store.close()


def test_acquire_reports_progress_and_collects_the_record(store, tmp_path):
    plan = make_plan(0.0005, seed=2)
    reports = []
    with simulator("glossy-plastic", "--speed", "0") as (_, url):
        result = acquire(store, url, plan=plan, every=200, output=tmp_path / "t.binary", on_progress=reports.append)
    assert result.completed and result.state == "completed" and result.reason is None
    assert result.readings == result.planned == len(plan)
    assert result.table == str(tmp_path / "t.binary") and (tmp_path / "t.binary").is_file()
    assert result.error_estimate is not None and result.error_estimate["readings"] <= len(plan)
    assert result.metrics is None  # no reference given
    assert len(reports) >= 2 and all({"planned", "done", "readings_per_s", "estimate"} <= set(r) for r in reports)
    done = [r["done"] for r in reports]
    assert done == sorted(done) and done[-1] == len(plan)
    assert store.get_run(result.run)["readings"] == len(plan)
    assert list(result.as_dict()) == ["run", "state", "reason", "readings", "planned", "seconds",
                                      "readings_per_s", "error_estimate", "estimated_render_psnr", "metrics",
                                      "table", "method", "estimate_regions"]
    assert result.method == "fast"  # no prior named, and none built (conftest)
    assert result.estimated_render_psnr > 20  # the final table's, from the last held-out version


def test_acquire_on_a_dead_port_returns_a_failed_run(store):
    result = acquire(store, "socket://127.0.0.1:1", plan=make_plan(0.0005, seed=2))
    assert result.state == "failed" and not result.completed
    assert "127.0.0.1:1" in result.reason and result.readings == 0 and result.table is None


def test_a_session_needs_a_plan_or_a_known_run(store):
    with pytest.raises(SessionError, match="either a plan"):
        AcquireSession(store, "socket://127.0.0.1:1")
    with pytest.raises(NotFound, match=r"store\.sqlite: no run with id 7"):
        AcquireSession(store, "socket://127.0.0.1:1", run_id=7)
    assert issubclass(SessionError, GonioError)


def test_material_table_and_name():
    assert material_table("fabric").shape == (90, 90, 180, 3)
    with pytest.raises(UnknownMaterial, match="unknown material 'velvet'"):
        material_table("velvet")
    assert material_name("some/dir/dark-red-paint.binary") == "dark-red-paint"
    assert material_name("glossy-plastic") == "glossy-plastic"


def _demo_result():
    return DemoResult(
        metrics={"render_psnr": 40.5, "paper_psnr": 41.5, "log_rmse": 0.35}, readings=90, seconds=12.0,
        table="out/fabric.binary", png="out/comparison.png", report="out/report.md", db="out/demo.sqlite", run=1,
        state="completed", planned=100, material="fabric", rate=0.05, seed=0, device="socket://127.0.0.1:9",
        acquisition_seconds=3.0, readings_per_s=30.0, final_reconstruction_seconds=4.0, exposure_ms=20.0,
        saturation_retries=2, error_estimate=None, estimated_render_psnr=41.25, timings={"setup": 1.0},
        command="gonio demo",
        history=[{"version": 1, "readings": 50, "log_rmse": 0.5, "psnr": None, "seconds": 1.0}])


def test_the_demo_record_keeps_the_order_of_gonio_demo_json():
    record = _demo_result().as_dict()
    assert list(record) == ["render_psnr", "paper_psnr", "log_rmse", "readings", "seconds", "table", "png",
                            "report", "db", "run", "state", "planned", "material", "rate", "seed", "device",
                            "acquisition_seconds", "readings_per_s", "final_reconstruction_seconds",
                            "exposure_ms", "saturation_retries", "error_estimate", "estimated_render_psnr",
                            "timings", "command", "exposure", "exposures", "rig_seconds", "estimate_regions", "method"]


def test_the_demo_report():
    result = _demo_result()
    text = demo_report(result.as_dict(), {"rate": 0.05, "entries": 100}, result.history)
    assert text.startswith("# gonio demo: fabric\n\nCommand: `gonio demo`\n")
    assert "- run 1: completed, 90 readings of 100 planned, stored in `demo.sqlite`" in text
    assert "| 1 | 50 | 0.5000 | – | – | 1.00 |" in text
    assert "estimated render PSNR (no truth used): 41.25 dB." in text
    regions = {"measured": float("inf"), "in_reach": 55.24, "out_of_reach": 47.06}
    located = demo_report({**result.as_dict(), "estimate_regions": regions}, {"rate": 0.05, "entries": 100}, [])
    assert ("41.25 dB. Were only these in error: the measured cells no error, the other cells in reach 55.2 dB, "
            "the cells out of the rig's reach 47.1 dB") in located
    assert "- render PSNR (metric 1)  40.50 dB" in text and "- log RMSE (metric 3)     0.3500" in text
    assert text.endswith("Total: 12.0 s. Picture: `comparison.png`.\n")
