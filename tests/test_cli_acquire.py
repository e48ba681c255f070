"""``gonio acquire`` and ``gonio demo`` (gonio/cli/acquire.py), end to end against a real simulator.

The demo's own end-to-end test (a full 5 % run) is in test_engine.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from gonio.acquisition.store import Store
from gonio.export.provenance import file_digest, read_sidecar, sidecar_path
from gonio.reconstruction.merl import read_merl
from gonio.sim.launch import simulator

from cli_support import assert_one_line_error, run_gonio, strict_json


@pytest.fixture(scope="module")
def device():
    """A simulator of glossy-plastic at full speed, for the module's runs."""
    with simulator("glossy-plastic", "--speed", "0", "--seed", "1") as (_, url):
        yield url


def test_plan_acquire_and_refuse_to_redo_a_completed_run(device, tmp_path):
    plan_file, db, table = tmp_path / "plan.json", tmp_path / "store.sqlite", tmp_path / "table.binary"
    planned = run_gonio("plan", "--rate", "0.0005", "--seed", "2", "-o", plan_file, "--json")
    assert planned.returncode == 0, planned.stderr
    entries = strict_json(planned.stdout)["entries"]
    assert 0 < entries < 1000

    result = run_gonio("acquire", "--device", device, "--plan", plan_file, "--db", db, "--json", "-o", table,
                       "--reference", "glossy-plastic")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    record = strict_json(result.stdout)  # stdout is pure JSON
    assert list(record) == ["run", "state", "reason", "readings", "planned", "seconds", "readings_per_s",
                            "error_estimate", "estimated_render_psnr", "metrics", "table", "method", "estimate_regions",
                            "provenance"]
    assert record["state"] == "completed" and record["reason"] is None
    assert record["readings"] == record["planned"] == entries
    assert record["seconds"] > 0 and record["readings_per_s"] > 0
    assert record["table"] == str(table)
    assert set(record["metrics"]) == {"render_psnr", "paper_psnr", "log_rmse"}
    # a few hundred readings of a smooth material: 2 dB under the lowest Metric 1 of this plan on simulator
    # seeds 0, 1, 2 (33.29, 33.31, 33.31 dB; no bench has the case)
    assert record["metrics"]["render_psnr"] > 31.2

    merl = read_merl(table)  # a valid MERL file: header and size checked by the reader
    assert merl.shape == (90, 90, 180, 3) and np.isfinite(merl).all()
    # its provenance record beside it: the run's, tied to this very file
    sidecar = read_sidecar(record["provenance"])
    assert record["provenance"] == str(sidecar_path(table))
    assert sidecar["source"]["run"] == record["run"] and sidecar["source"]["readings"] == entries
    assert sidecar["output"]["sha256"] == file_digest(table) and sidecar["quantity"]["unit"] == "1/sr"
    assert sidecar["reconstruction"]["method"] == record["method"]

    store = Store(db)
    run = store.get_run(record["run"])
    assert run["state"] == "completed" and run["readings"] == entries
    readings = store.readings(record["run"], limit=10 * entries)
    assert len(readings) == entries and len({r["entry"] for r in readings}) == entries
    store.close()

    again = run_gonio("acquire", "--device", device, "--db", db, "--run", record["run"])
    assert_one_line_error(again, f"run {record['run']}", "completed")
