"""The API's readings carry their sigma: the JSON page, the CSV and npz exports, on a migrated version 2 store.

The service opens ``data/store_v2_start.sql`` (a store made by the version 2
code; see ``test_store_migration.py``) with one more run whose readings
have a sigma, over a real uvicorn server.  A plan file's rig may give the
sensor's figures; a bad one is a 422 naming the field.
"""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from gonio.acquisition.store import Store
from gonio.devices.rig_model import RigModel
from gonio.devices.sensor import SensorModel

from api_support import client, thread_server
from store_support import v2_start_file


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    db = v2_start_file(tmp_path_factory.mktemp("readings") / "gonio.sqlite")
    with Store(db) as store:  # migrated; then a run measured by today's code (sigma known)
        plan = store.get_plan(1)
        run_id = store.create_run(1, "sim:glossy-plastic", reference="glossy-plastic")
        store.set_state(run_id, "running")
        rows = []
        for i, entry in enumerate(plan["entries"][:3]):
            rho, sigma = ((0.1, 0.2, 0.3), (0.001, 0.002, 1 / 300)) if i != 1 else (None, None)
            rows.append((entry["entry"], entry["cell"], entry["pose_deg"], (1e4, 2e4, 3e4), 100.0, 1e6, 10.0, 1, 0,
                         1.7e9 + i, rho, sigma))
        store.add_readings(run_id, rows)
        store.set_state(run_id, "completed")
    with thread_server(db) as (url, _):
        with client(url) as http:
            yield http, run_id


def test_the_readings_page_returns_sigma(server):
    http, run_id = server
    new = http.get(f"/runs/{run_id}/readings").json()["readings"]
    assert [r["sigma"] for r in new] == [[0.001, 0.002, 1 / 300], None, [0.001, 0.002, 1 / 300]]
    assert new[1]["reflectance"] is None
    old = http.get("/runs/1/readings").json()["readings"]
    assert len(old) == 8 and all(r["sigma"] is None for r in old)  # stored before gonio kept a sigma
    assert all(r["reflectance"] is not None for i, r in enumerate(old) if i != 3)
    schema = http.get("/openapi.json").json()["components"]["schemas"]
    assert "sigma [3]" in schema["ReadingsPage"]["properties"]["readings"]["description"]


def test_the_exports_have_the_sigma_columns(server):
    http, run_id = server
    text = http.get(f"/runs/{run_id}/readings.csv").text
    rows = list(csv.DictReader(io.StringIO(text)))
    assert text.splitlines()[0].endswith("reflectance_b,sigma_r,sigma_g,sigma_b")
    assert [row["sigma_b"] for row in rows] == [repr(1 / 300), "", repr(1 / 300)]
    data = np.load(io.BytesIO(http.get(f"/runs/{run_id}/readings.npz").content))
    assert data["sigma"].shape == (3, 3) and np.isnan(data["sigma"][1]).all()
    assert data["sigma"][0].tolist() == [0.001, 0.002, 1 / 300]
    old = np.load(io.BytesIO(http.get("/runs/1/readings.npz").content))
    assert old["sigma"].shape == (8, 3) and np.isnan(old["sigma"]).all()


def test_a_plan_file_takes_the_rigs_sensor_and_bounds_it(server):
    http, _ = server
    assert RigModel.default().as_dict()["sensor"] == {"read_noise": 5.0, "electrons_per_count": 1.0}
    plan = http.get("/plans/1/file").json()  # a version 2 plan: its rig has no sensor table
    assert "sensor" not in plan["rig"]
    for sensor, field in (({"read_noise": -1}, "read_noise"), ({"electrons_per_count": 0}, "electrons_per_count"),
                          ({"read_nose": 5}, "read_nose"), ({"read_noise": "5"}, "read_noise")):
        response = http.post("/plans", json={"file": {**plan, "rig": {**plan["rig"], "sensor": sensor}}})
        assert response.status_code == 422 and field in response.json()["detail"], response.text
    response = http.post("/plans", json={"file": {**plan, "rig": {**plan["rig"], "sensor": {"read_noise": 2.5}}}})
    assert response.status_code == 201, response.text
    stored = http.get(f"/plans/{response.json()['id']}/file").json()
    assert stored["rig"]["sensor"] == {"read_noise": 2.5}  # the file as given; the key left out is the default's
    assert RigModel.from_dict(stored["rig"]).sensor == SensorModel(2.5, 1.0)
