"""docs/bluesky.md: its example runs as written (a RunEngine, the simulator process, gonio's store)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip("bluesky")  # the test command installs gonio[bluesky]; CI never skips (conftest)

DOC = Path(__file__).resolve().parents[1] / "docs" / "bluesky.md"


def _example(name="bluesky-example"):
    found = re.search(rf"<!-- {name} -->\s*```python\n(.*?)```\s*<!-- /{name} -->", DOC.read_text(), re.S)
    assert found, f"{DOC} has no {name} block"
    return found.group(1)


def test_the_example_runs_and_measures_the_plan(capsys):
    exec(compile(_example(), str(DOC), "exec"), {"__name__": "bluesky_example"})
    out = capsys.readouterr().out.splitlines()
    state, readings, _, planned, _ = out[0].split()
    assert state == "completed" and readings == planned and int(planned) > 100
    psnr = float(out[1].split(":")[1].split()[0])
    assert 20 < psnr < 80
    assert float(out[2].split(":")[1].split()[0]) > 0
    table = Path(out[3].split(": ", 1)[1])
    assert table.stat().st_size == 90 * 90 * 180 * 3 * 8 + 12  # a MERL .binary file


def test_the_fly_example_runs_and_measures_the_plan(capsys):
    exec(compile(_example("bluesky-fly-example"), str(DOC), "exec"), {"__name__": "bluesky_fly_example"})
    out = capsys.readouterr().out.splitlines()
    state, readings, _, planned, _ = out[0].split()
    assert state == "completed" and readings == planned and int(planned) > 100
    assert 20 < float(out[1].split(":")[1].split()[0]) < 80


def test_the_page_names_what_the_code_has():
    from gonio.bluesky import callback, plans

    text = DOC.read_text()
    for name in ("brdf_scan", "brdf_fly", "RigFlyer", "FlyChunk", "GonioCallback", "measured_entries", "watch",
                 "references_every", "skip", "chunk=100"):
        assert name in text
    assert plans.DEFAULT_CHUNK == 100
    assert plans.REFERENCE_GAP_S == 30.0 and "30 s" in text
    assert callable(callback.GonioCallback.measured_entries)
