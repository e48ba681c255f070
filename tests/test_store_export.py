"""Exports of a run's readings: CSV and ``.npz`` files, written atomically, numbers exact."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from gonio.acquisition.store import NotFound, Store
from gonio.acquisition.store.export import export_csv, export_npz
from gonio.acquisition.store.rows import READING_COLUMNS

import store_support
from store_support import DATA, reading_args, running_run, v2_file

plan, store = store_support.plan, store_support.store  # the fixtures


def test_exports(store, plan, tmp_path):
    run_id = running_run(store, plan)
    for i in range(6):
        calibrated = i != 2
        store.add_reading(run_id, **reading_args(plan, i, reflectance=(0.1 * i, 0.2, 1 / 3) if calibrated else None),
                          sigma=(0.001 * i, 0.002, 1 / 300) if calibrated and i != 4 else None)
    store.export_csv(run_id, tmp_path / "run.csv")
    with open(tmp_path / "run.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    expected = store.readings(run_id)
    for row, r in zip(rows, expected):
        assert int(row["entry"]) == r["entry"] and int(row["cell"]) == r["cell"]
        assert [float(row[k]) for k in ("la", "le", "sa", "se")] == r["pose_deg"]  # exact
        assert [float(row[k]) for k in "rgb"] == r["counts"]
        if r["reflectance"] is None:
            assert row["reflectance_r"] == row["reflectance_g"] == ""
        else:
            assert float(row["reflectance_b"]) == 1 / 3
        if r["sigma"] is None:  # not calibrated, or unknown
            assert row["sigma_r"] == row["sigma_g"] == row["sigma_b"] == ""
        else:
            assert [float(row[k]) for k in ("sigma_r", "sigma_g", "sigma_b")] == r["sigma"]
            assert float(row["sigma_b"]) == 1 / 300
    assert [r["sigma"] is None for r in expected] == [False, False, True, False, True, False]
    store.export_npz(run_id, tmp_path / "run.npz")
    with np.load(tmp_path / "run.npz") as data:
        arrays = store.reading_arrays(run_id)
        assert int(data["run_id"]) == run_id
        assert data["sigma"].shape == (6, 3) and np.isnan(data["sigma"][[2, 4]]).all()
        assert data["sigma"][5].tolist() == [0.005, 0.002, 1 / 300]
        for key, value in arrays.items():
            np.testing.assert_array_equal(data[key], value)
    assert not list(tmp_path.glob(".*tmp"))


def test_a_version_2_file_exports_what_version_2_did_with_empty_sigma_columns(tmp_path):
    with Store(v2_file(tmp_path / "v2.db")) as store:  # migrated to version 3: sigma unknown (NULL)
        export_csv(store, 1, tmp_path / "run1.csv")
        export_npz(store, 1, tmp_path / "run1.npz")
        arrays = store.reading_arrays(1)
    old = (DATA / "store_v2_run1.csv").read_text().splitlines()
    assert (tmp_path / "run1.csv").read_text().splitlines() == (
        [old[0] + ",sigma_r,sigma_g,sigma_b"] + [line + ",,," for line in old[1:]])
    with np.load(tmp_path / "run1.npz") as data:
        assert int(data["run_id"]) == 1 and int(data["plan_id"]) == 1
        assert data["run_id"].dtype == data["plan_id"].dtype == np.int64
        assert np.isnan(data["reflectance"][1]).all() and data["flags"].tolist() == [0, 1, 2]
        assert data["sigma"].shape == (3, 3) and np.isnan(data["sigma"]).all()
        for key, value in arrays.items():
            np.testing.assert_array_equal(data[key], value)


def test_a_run_without_readings_exports_a_header_and_empty_arrays(store, plan, tmp_path):
    run_id = running_run(store, plan)
    store.export_csv(run_id, tmp_path / "run.csv")
    assert (tmp_path / "run.csv").read_text().splitlines() == [",".join(READING_COLUMNS)]
    store.export_npz(run_id, tmp_path / "run.npz")
    with np.load(tmp_path / "run.npz") as data:
        assert data["pose_deg"].shape == (0, 4) and data["ids"].shape == (0,)
    with pytest.raises(NotFound, match="no run with id 99"):
        export_npz(store, 99, tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()
