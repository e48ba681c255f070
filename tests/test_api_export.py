"""The renderer exports over HTTP: ``GET /runs/{id}/export?format=`` and ``GET /runs/{id}/provenance``.

A real uvicorn server (in a thread) over a real store, a simulator the
service launches, and a short run (the first 1,000 entries of a 0.2 %
plan of the built-in glossy plastic) with a reference, so the final table,
its record and its exports are all real.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from gonio.export import FORMATS
from gonio.reconstruction.merl import read_merl

from api_support import client, cut_plan, thread_server, wait_for_run

MATERIAL = "glossy-plastic"
ENTRIES = 1000


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """``(url, run_id, created_id, data_dir)``: a completed run with its final table, and a run never started."""
    folder = tmp_path_factory.mktemp("export")
    with thread_server(folder / "gonio.sqlite") as (url, app):
        with client(url) as http:
            plan = http.post("/plans", json={"rate": 0.002, "seed": 4}).json()["id"]
            plan = cut_plan(http, plan, ENTRIES)
            device = http.post("/devices", json={"simulator": {"material": MATERIAL, "speed": 0}})
            assert device.status_code == 201, device.text
            device = device.json()["id"]
            created = http.post("/runs", json={"plan_id": plan, "device_id": device}).json()["id"]
            run = http.post("/runs", json={"plan_id": plan, "device_id": device, "reference": MATERIAL,
                                           "every": 1000}).json()["id"]
            assert http.post(f"/runs/{run}/start").status_code == 200
            wait_for_run(http, run, lambda r: r["state"] == "completed" and (r["estimate"] or {}).get("final"))
        yield url, run, created, folder / "gonio.sqlite.d"


def test_the_provenance_of_a_completed_run(finished):
    url, run, _, _ = finished
    with client(url, token=None) as http:  # a GET: open
        response = http.get(f"/runs/{run}/provenance")
        assert response.status_code == 200, response.text
        record = response.json()
        view = http.get(f"/runs/{run}").json()
    assert record["format"] == "gonio-provenance" and record["quantity"]["unit"] == "1/sr"
    assert record["source"]["run"] == run and record["source"]["readings"] == ENTRIES == view["progress"]["done"]
    assert record["reconstruction"]["final"] is True and record["reconstruction"]["method"] == "fast"
    assert record["reconstruction"]["metrics_against_reference"]["render_psnr"] == pytest.approx(
        view["metrics"]["render_psnr"])
    assert record["white_reference"]["references"] >= 1 and record["uncertainty"]["readings_with_sigma"] == ENTRIES
    assert record["plan"]["entries"] == ENTRIES and record["rig"]["reach"]["reachable"] > 0
    assert "output" not in record or record["output"] is None


def test_the_merl_export_is_the_table_with_its_record(finished):
    url, run, _, _ = finished
    with client(url, token=None) as http:
        table = http.get(f"/runs/{run}/table")
        export = http.get(f"/runs/{run}/export")  # merl is the default
        assert export.status_code == 200, export.text
        assert export.content == table.content
        assert table.headers["link"] == f'</runs/{run}/provenance>; rel="describedby"'
        assert export.headers["x-gonio-estimate-final"] == "true"
        assert f'filename="run-{run}.binary"' in export.headers["content-disposition"]
        link = export.headers["link"]
        assert link == f'</runs/{run}/provenance?format=merl>; rel="describedby"'
        record = http.get(link[1:link.index(">")]).json()
    assert record["output"]["format"] == "merl" and record["output"]["lossless"] is True
    assert record["output"]["sha256"] == hashlib.sha256(export.content).hexdigest()
    assert record["output"]["bytes"] == len(export.content)


def _loads(name, path):
    """The format's own consumer takes the file: Mitsuba 3, MaterialX's validation, pygltflib, our MERL reader."""
    if name == "merl":
        return np.isfinite(read_merl(path)).all()
    if name == "materialx":
        from gonio.export.materialx_doc import validate_materialx

        validate_materialx(path.read_text())
        return True
    if name == "gltf":
        import pygltflib

        return len(pygltflib.GLTF2().load(str(path)).materials) == 1
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    if name == "mitsuba":
        return mi.load_dict({"type": "measured", "filename": str(path)}) is not None
    return mi.load_string(path.read_text()) is not None


def test_every_format_is_offered_and_its_consumer_takes_it(finished, tmp_path):
    url, run, _, _ = finished
    with client(url, token=None) as http:
        for name, spec in FORMATS.items():
            response = http.get(f"/runs/{run}/export", params={"format": name})
            assert response.status_code == 200, (name, response.text)
            assert response.headers["content-type"].startswith(spec.media_type)
            assert f'filename="run-{run}{spec.suffix}"' in response.headers["content-disposition"]
            path = tmp_path / f"run{spec.suffix}"
            path.write_bytes(response.content)
            assert _loads(name, path), name
            record = http.get(f"/runs/{run}/provenance", params={"format": name}).json()
            assert record["output"]["format"] == name
            assert record["output"]["sha256"] == hashlib.sha256(response.content).hexdigest()
            assert (record.get("fit") is not None) == spec.fitted
            if spec.fitted:
                assert record["fit"]["model"] == "principled" and record["fit"]["render_psnr_against_table"] > 20
                assert "&model=principled" in response.headers["link"]
        fits = {http.get(f"/runs/{run}/provenance", params={"format": name}).json()["fit"]["seconds"]
                for name in ("materialx", "gltf", "mitsuba-scene")}
        assert len(fits) == 1  # one fit of the estimate serves the three fitted formats


def test_bad_formats_models_and_runs_are_refused(finished):
    url, run, created, _ = finished
    with client(url, token=None) as http:
        for params, named in (({"format": "obj"}, "format"), ({"format": "merl", "model": "phong"}, "model")):
            bad = http.get(f"/runs/{run}/export", params=params)
            assert bad.status_code == 422 and named in bad.json()["detail"], bad.text
            assert http.get(f"/runs/{run}/provenance", params=params).status_code == 422
        assert http.get("/runs/987654/export").status_code == 404
        assert "987654" in http.get("/runs/987654/provenance").json()["detail"]
        # a run never started: no table to export (409), but its record of plan and rig is there
        no_table = http.get(f"/runs/{created}/export")
        assert no_table.status_code == 409 and "no reconstructed table yet" in no_table.json()["detail"]
        assert http.get(f"/runs/{created}/provenance", params={"format": "gltf"}).status_code == 409
        early = http.get(f"/runs/{created}/provenance")
        assert early.status_code == 200, early.text
        assert early.json()["reconstruction"] is None and early.json()["source"]["readings"] == 0


def test_exports_are_made_once_per_estimate(finished):
    url, run, _, data_dir = finished
    with client(url, token=None) as http:
        first = http.get(f"/runs/{run}/provenance", params={"format": "merl"}).json()
        second = http.get(f"/runs/{run}/provenance", params={"format": "merl"}).json()
    assert first["output"]["written"] == second["output"]["written"]  # the same file, not written again
    exports = sorted(p.name for p in data_dir.glob(f"run-{run}-export-merl-*"))
    assert len(exports) == 2 and exports[1] == exports[0] + ".provenance.json"
