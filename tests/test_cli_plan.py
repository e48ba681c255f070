"""``gonio plan``: what it prints, the file it writes, and the arguments it refuses."""

from __future__ import annotations

import json

import pytest

from gonio import cli
from gonio.acquisition.estimate import format_duration
from gonio.acquisition.plan import Plan

from cli_support import run_gonio


def test_cli_plan(tmp_path, capsys):
    out = tmp_path / "plan.json"
    assert cli.main(["plan", "--rate", "1%", "--seed", "3", "--exposure", "10", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    for words in ("cells planned", "cells unreachable", "estimated duration", "full-grid run", "travel saved",
                  f"wrote {out}"):
        assert words in printed, printed
    loaded = Plan.load(out)
    assert f"{loaded.counts['planned']:,}" in printed and f"{loaded.counts['unreachable']:,}" in printed
    assert format_duration(loaded.estimated_seconds) in printed
    assert format_duration(loaded.full_grid_seconds) in printed

    out2 = tmp_path / "plan2.json"
    assert cli.main(["plan", "--rate", "0.01", "--seed", "3", "--block", "10x10x20", "-o", str(out2), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["block"] == [10, 10, 20] and summary["output"] == str(out2)
    assert summary["entries"] == summary["counts"]["planned"] == len(Plan.load(out2))


@pytest.mark.parametrize("args,words", [
    (["--rate", "0"], ["--rate", "(0, 1]"]),
    (["--rate", "abc"], ["--rate", "not a number"]),
    (["--rate", "0.05", "--block", "10x10"], ["--block"]),
    (["--rate", "0.05", "--exposure", "-1"], ["--exposure"]),
])
def test_cli_plan_bad_arguments(tmp_path, args, words):
    result = run_gonio("plan", *args, "-o", tmp_path / "p.json", timeout=120)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gonio: error: "), result.stderr
    for word in words:
        assert word in lines[0]
    assert not (tmp_path / "p.json").exists()


def test_cli_plan_bad_rig_and_output(tmp_path, capsys):
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text("settle_time = -1\n")
    assert cli.main(["plan", "--rate", "0.01", "--rig", str(rig_file), "-o", str(tmp_path / "p.json")]) == 2
    assert "rig.toml" in capsys.readouterr().err
    assert cli.main(["plan", "--rate", "0.01", "-o", str(tmp_path / "nowhere" / "p.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
