"""The shipped measured materials: gonio's evaluation of the fits, their names, the table cache, and every
command and the API taking them by name."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gonio.errors import GonioError
from gonio.reconstruction import materials, measured
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.grid import CHANNEL_SCALE, TABLE_SHAPE
from gonio.reconstruction.merl import FILE_BYTES, read_merl

from api_support import client, cut_plan, thread_server, wait_for_run
from cli_support import assert_one_line_error, run_gonio

ROOT = Path(__file__).resolve().parent.parent

#: dark-red-paint at a few cells, as ../shared/tools/nbrdf_to_merl.py gives it (9 significant digits).
DARK_RED_PAINT = {
    (0, 0, 0): (0.0921856165, 0.015733242, 0.0086029768),
    (10, 45, 90): (0.099850893, 0.0246239901, 0.0190178156),
    (45, 30, 60): (0.0861938, 0.0130892992, 0.00636792183),
    (70, 10, 5): (0.0787702799, 0.0115321875, 0.00306820869),
    (30, 60, 170): (0.127490163, 0.0529913902, 0.047410965),
}


def _shared_tool():
    folder = os.environ.get("GONIO_SHARED_DIR")
    tool = (Path(folder) if folder else ROOT.parent / "shared") / "tools" / "nbrdf_to_merl.py"
    return tool if tool.is_file() else None


@pytest.fixture(scope="module")
def dark_red_paint():
    return measured.evaluate("merl", "dark-red-paint")


def test_evaluate_is_the_shared_tools_table(dark_red_paint, tmp_path, merl_file):
    """Where ../shared is (CI has it): the same numbers, and the cached file byte for byte; else stored values."""
    table = dark_red_paint
    assert table.shape == TABLE_SHAPE and table.dtype == np.float64
    valid = geometric_valid_mask()
    assert np.array_equal(np.all(table >= 0, axis=-1), valid)
    assert np.array_equal(table[~valid], np.broadcast_to(-CHANNEL_SCALE, (int((~valid).sum()), 3)))
    for cell, rgb in DARK_RED_PAINT.items():
        np.testing.assert_allclose(table[cell], rgb, rtol=1e-6)
    tool = _shared_tool()
    if tool is None:
        return
    subprocess.run([sys.executable, str(tool), "dark-red-paint", "-o", str(tmp_path)], check=True,
                   capture_output=True)
    theirs = tmp_path / "dark-red-paint.binary"
    assert np.array_equal(table, read_merl(theirs))
    ours = measured.table_path("merl", "dark-red-paint", cache=tmp_path / "cache")
    assert ours.read_bytes() == theirs.read_bytes()


def test_names_and_describe():
    assert measured.DATABASES == ("merl", "rgl", "nielsen")
    counts = {db: len(measured.names(db)) for db in measured.DATABASES}
    assert counts == {"merl": 100, "rgl": 51, "nielsen": 8}
    assert "dark-red-paint" in measured.names("merl") and "cardboard_rgb" in measured.names("rgl")
    records = measured.describe()
    assert len(records) == 159 and {r["db"] for r in records} == set(measured.DATABASES)
    (record,) = [r for r in measured.describe("nielsen") if r["name"] == "bluebook"]
    assert record["qualified"] == "nielsen/bluebook" and record["unique"] and "Nielsen" in record["source"]
    assert isinstance(record["cached"], bool)
    for call in (lambda: measured.names("cure"), lambda: measured.describe("MERL")):
        with pytest.raises(measured.MeasuredError, match="unknown database .*merl, rgl, nielsen") as info:
            call()
        assert isinstance(info.value, GonioError) and isinstance(info.value, ValueError)
    with pytest.raises(measured.MeasuredError, match="no material 'dark-red-pain' in merl .*dark-red-paint"):
        measured.evaluate("merl", "dark-red-pain")


def test_resolve():
    assert measured.resolve("merl/dark-red-paint") == ("merl", "dark-red-paint")
    assert measured.resolve("dark-red-paint") == ("merl", "dark-red-paint")
    assert measured.resolve("cardboard") == ("nielsen", "cardboard")
    assert measured.resolve("rgl/cardboard_rgb") == ("rgl", "cardboard_rgb")
    for text in ("cure/dark-red-paint", "merl/cardboard", "merl/", "/dark-red-paint", "dark-red-paint.binary",
                 "velvet", "", "x" * 10_000, None, 3, "merl/dark-red-paint/x"):
        assert measured.resolve(text) is None, text


def test_an_ambiguous_bare_name_lists_the_qualified_choices(monkeypatch):
    # No bare name is in two of the shipped databases; a catalogue where one is stands in for a future one.
    catalogue = dict(measured._catalogue())
    catalogue["rgl"] = catalogue["rgl"] + ("dark-red-paint",)
    monkeypatch.setattr(measured, "_catalogue", lambda: catalogue)
    with pytest.raises(measured.MeasuredError, match="give one of merl/dark-red-paint, rgl/dark-red-paint"):
        measured.resolve("dark-red-paint")
    assert measured.resolve("rgl/dark-red-paint") == ("rgl", "dark-red-paint")


def test_a_file_of_that_name_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert materials.shipped("dark-red-paint") == ("merl", "dark-red-paint") and materials.is_named("dark-red-paint")
    built = materials.builtin_table("fabric")
    from gonio.reconstruction.merl import write_merl

    write_merl(tmp_path / "dark-red-paint", built)
    assert materials.shipped("dark-red-paint") is None and not materials.is_named("dark-red-paint")
    np.testing.assert_allclose(materials.load_material("dark-red-paint"), built, rtol=1e-12)
    np.testing.assert_allclose(materials.check_material("dark-red-paint"), built, rtol=1e-12)
    assert materials.shipped("merl/dark-red-paint") == ("merl", "dark-red-paint")  # no such file: the shipped one


def test_unknown_material_says_what_is_accepted():
    with pytest.raises(materials.UnknownMaterial) as info:
        materials.material_table("merl/dark-red-pain")
    message = str(info.value)
    assert "did you mean merl/dark-red-paint" in message and "gonio materials" in message and "NAME.binary" in message


def test_the_cache_is_written_once_atomically_and_a_damaged_file_is_written_again(tmp_path, monkeypatch,
                                                                                    dark_red_paint):
    monkeypatch.setenv("GONIO_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("GONIO_MERL_DIR", raising=False)
    path = measured.table_path("merl", "dark-red-paint")
    assert path == tmp_path / "cache" / "tables" / "merl" / "dark-red-paint.binary"
    assert path.stat().st_size == FILE_BYTES and os.listdir(path.parent) == [path.name]  # no temporary left
    assert np.array_equal(measured.load("merl", "dark-red-paint"), dark_red_paint)
    written = path.stat().st_mtime_ns
    assert measured.table_path("merl", "dark-red-paint") == path and path.stat().st_mtime_ns == written

    with open(path, "r+b") as f:  # an interrupted copy: too short
        f.truncate(FILE_BYTES // 2)
    assert np.array_equal(measured.load("merl", "dark-red-paint"), dark_red_paint)
    assert path.stat().st_size == FILE_BYTES

    with open(path, "r+b") as f:  # the right size, but a NaN inside
        f.seek(12 + 8 * 1000)
        f.write(np.array([np.nan], dtype="<f8").tobytes())
    assert np.array_equal(measured.load("merl", "dark-red-paint"), dark_red_paint)
    assert np.array_equal(read_merl(path), dark_red_paint) and os.listdir(path.parent) == [path.name]


def test_gonio_merl_dir_overrides_the_cache_for_the_files_it_holds(tmp_path, monkeypatch):
    from gonio.reconstruction.merl import write_merl

    monkeypatch.setenv("GONIO_CACHE_DIR", str(tmp_path / "cache"))
    own = tmp_path / "own"
    own.mkdir()
    write_merl(own / "chrome-steel.binary", materials.builtin_table("rough-metal"))
    monkeypatch.setenv("GONIO_MERL_DIR", str(own))
    assert measured.table_path("merl", "chrome-steel") == own / "chrome-steel.binary"
    np.testing.assert_allclose(measured.load("merl", "chrome-steel"), materials.builtin_table("rough-metal"),
                               rtol=1e-12)
    with open(own / "chrome-steel.binary", "r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match="chrome-steel.binary: file too short"):  # the user's file: never rewritten
        measured.load("merl", "chrome-steel")
    assert (own / "chrome-steel.binary").stat().st_size == 100
    assert not (tmp_path / "cache").exists()


# --------------------------------------------------------------------------- the commands and the API


def test_gonio_materials_lists_them():
    result = run_gonio("materials", "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["count"] == len(data["materials"]) == 159 and data["builtin"] == list(materials.BUILTIN)
    assert {"db": "merl", "name": "dark-red-paint", "qualified": "merl/dark-red-paint", "unique": True} \
        .items() <= next(r for r in data["materials"] if r["name"] == "dark-red-paint").items()
    human = run_gonio("materials", "--db", "nielsen")
    assert human.returncode == 0 and "nielsen (8, " in human.stdout and "bluebook" in human.stdout
    assert "dark-red-paint" not in human.stdout and "Sztrajman" in human.stdout
    assert_one_line_error(run_gonio("materials", "--db", "cure"), "--db", "'merl', 'rgl', 'nielsen'")


def test_eval_and_trial_take_a_shipped_material_by_name(merl_file):
    merl_file("dark-red-paint")  # the table in the cache already (the subprocesses read it)
    same = run_gonio("eval", "merl/dark-red-paint", "dark-red-paint", "--json")
    assert same.returncode == 0, same.stderr
    assert json.loads(same.stdout) == {"render_psnr": None, "paper_psnr": None, "log_rmse": 0.0}
    other = run_gonio("eval", "merl/dark-red-paint", merl_file("dark-red-paint"), "--json")
    assert other.returncode == 0 and json.loads(other.stdout)["render_psnr"] is None
    trial = run_gonio("trial", "merl/dark-red-paint", "--rate", "0.002", "--json")
    assert trial.returncode == 0, trial.stderr
    record = json.loads(trial.stdout)
    assert record["material"] == "dark-red-paint" and record["render_psnr"] > 25
    assert_one_line_error(run_gonio("eval", "merl/dark-red-pain", "fabric"), "unknown reference 'merl/dark-red-pain'",
                          "did you mean merl/dark-red-paint")


def test_the_api_takes_a_shipped_material_and_reference(tmp_path, merl_file):
    merl_file("dark-red-paint")
    with thread_server(tmp_path / "gonio.sqlite") as (url, app), client(url) as http:
        bad = http.post("/devices", json={"simulator": {"material": "merl/dark-red-pain"}})
        assert bad.status_code == 422 and "did you mean merl/dark-red-paint" in bad.json()["detail"]
        device = http.post("/devices", json={"simulator": {"material": "dark-red-paint", "speed": 0}})
        assert device.status_code == 201, device.text
        assert device.json()["simulator"]["material"] == "merl/dark-red-paint"
        plan = http.post("/plans", json={"rate": 0.001, "seed": 1}).json()
        plan_id = cut_plan(http, plan["id"], 300)
        run = http.post("/runs", json={"plan_id": plan_id, "device_id": device.json()["id"],
                                       "reference": "merl/dark-red-paint"})
        assert run.status_code == 201, run.text
        assert run.json()["reference"] == "merl/dark-red-paint"
        assert http.post(f"/runs/{run.json()['id']}/start").status_code == 200
        final = wait_for_run(http, run.json()["id"],
                             lambda r: r["state"] != "running" and (r["estimate"] or {}).get("final"))
        assert final["state"] == "completed" and final["metrics"]["render_psnr"] > 10
