"""A tiny run of ``gonio bench export`` (issue 14): one .bsdf row, one fit row, the targets and the report."""

from __future__ import annotations

import json

import pytest

from gonio.bench import common, export
from gonio.bench import export_report as report

from cli_support import assert_one_line_error, run_gonio

pytest.importorskip("mitsuba")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench-export")
    keep = out / "files"
    data = export.run(fit_materials=["dark-red-paint"], bsdf_materials=["dark-red-paint"], cells=500, out=out,
                      command="test", keep=keep)
    return out, keep, data


def test_tiny_bench_measures_every_target_and_writes_its_report(tiny):
    out, keep, data = tiny
    by_id = {t["id"]: t for t in data["targets"]}
    assert set(by_id) == {"a", "b", "b'", "c", "d"}
    assert all(t["complete"] for t in by_id.values())
    (row,) = data["bsdf"]
    assert row["render_psnr"] >= report.TARGET_BSDF_DB and by_id["a"]["passed"]
    (fit,) = data["fits"]
    assert fit["model"] == "principled" and fit["cells"] == 500 and fit["render_psnr"] > 30.0
    assert fit["mitsuba_vs_model_psnr"] > 40.0 and fit["mitsuba_vs_direct_psnr"] > 90.0
    assert abs(fit["difference_db"]) < 0.01 and by_id["b'"]["passed"]
    assert fit["materialx_valid"] and fit["gltf_loads"] and fit["mitsuba_scene_loads"] and by_id["c"]["passed"]
    assert fit["gltf_roundtrip_exact"]
    for suffix in (".mtlx", ".gltf", ".xml"):
        assert (keep / "fits" / f"dark-red-paint{suffix}").is_file()
    assert (keep / "bsdf" / "dark-red-paint.bsdf").is_file()
    saved = json.loads((out / "export.json").read_text(encoding="utf-8"))
    assert saved["fits"][0]["material"] == "dark-red-paint"
    markdown = (out / "export.md").read_text(encoding="utf-8")
    assert "## Targets" in markdown and "dark-red-paint" in markdown and "Command: `test`" in markdown


def test_resume_keeps_the_recorded_rows(tiny):
    out, _, data = tiny

    def refuse(name):
        raise AssertionError(f"{name} was measured again")

    again = export.run(fit_materials=["dark-red-paint"], bsdf_materials=["dark-red-paint"], cells=500, out=out,
                       command="test", resume=True, table_of=refuse)
    assert again["fits"][0]["render_psnr"] == pytest.approx(data["fits"][0]["render_psnr"])
    assert len(again["runs"]) == 2


def test_targets_fail_when_a_row_misses():
    data = {"config": {"fit_materials": ["x", "y"], "bsdf_materials": ["x"], "model": "principled", "cells": 1},
            "bsdf": [{"material": "x", "render_psnr": 30.0, "roundtrip_psnr": 28.0}],
            "fits": [{"material": "x", "render_psnr": 31.0, "difference_db": 1.4, "mitsuba_vs_model_psnr": 50.0,
                      "materialx_valid": True, "gltf_loads": False, "mitsuba_scene_loads": True,
                      "gltf_roundtrip_exact": False}]}
    by_id = {t["id"]: t for t in report.targets(data)}
    assert by_id["a"]["passed"] is False and by_id["b'"]["passed"] is False and by_id["c"]["passed"] is False
    assert by_id["d"]["passed"] is False and "did NOT read back" in by_id["d"]["detail"]
    assert by_id["b"]["complete"] is False and report.status(by_id["b"]).endswith("(partial)")
    assert "x gltf_loads" in by_id["c"]["detail"]


def test_bench_refuses_an_unknown_material(tmp_path):
    with pytest.raises(common.BenchError, match="not a MERL material"):
        export.run(fit_materials=["no-such-paint"], bsdf_materials=[], out=tmp_path)
    assert_one_line_error(run_gonio("bench", "export", "--materials", "no-such-paint", "--bsdf-materials",
                                    "--out", str(tmp_path)), "no-such-paint")
