"""gonio bench bluesky: alternating pairs, medians, the (c) verdict and its report (fake timers, in process).

The real bench (a 1 % plan through the three paths, minutes) is run by hand:
``gonio bench bluesky``; here the timers are replaced so the bookkeeping is
checked quickly, and the command's bad input is one error line.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("bluesky")  # the bench needs gonio[bluesky]; the test command installs it

from gonio.bench import bluesky as bench
from gonio.cli import main


def _timers(rates, calls, *, bluesky_counts_off=False, incomplete=None):
    """Timers giving ``rates[path]`` in turn, recording the order they ran in."""
    def make(path):
        def timer(plan, material, folder):
            calls.append(path)
            rate = rates[path].pop(0)
            entries = np.array(sorted(plan.entry_ids.tolist()))
            counts = np.ones((len(plan), 3)) * (2.0 if bluesky_counts_off and path == "bluesky" else 1.0)
            readings = len(plan) - (1 if incomplete == path else 0)
            return {"path": path, "state": "completed", "readings": readings, "planned": len(plan),
                    "seconds": readings / rate, "readings_per_s": rate, "duplicates": 0, "load_average": "0 0 0",
                    "_entries": entries, "_counts": counts}
        return timer
    return {path: make(path) for path in bench.PATHS}


def test_pairs_alternate_and_the_verdict_is_on_the_medians(tmp_path):
    calls = []
    rates = {"acquire": [400.0, 500.0, 600.0], "bluesky": [100.0, 300.0, 150.0],
             "bluesky-fly": [300.0, 250.0, 200.0]}
    data = bench.run(rate=0.0001, pairs=3, out=tmp_path, timers=_timers(rates, calls))
    assert calls == ["acquire", "bluesky", "bluesky-fly", "bluesky-fly", "bluesky", "acquire",
                     "acquire", "bluesky", "bluesky-fly"]
    assert data["acquire_readings_per_s"] == 500.0 and data["bluesky_readings_per_s"] == 150.0
    assert data["bluesky-fly_readings_per_s"] == 250.0
    assert data["bluesky_ratio"] == 0.3 and data["bluesky-fly_ratio"] == 0.5
    assert data["ratio"] == 0.5 and data["target_passed"] is True and data["all_complete"]
    saved = json.loads((tmp_path / "bluesky.json").read_text())
    assert saved["ratio"] == 0.5 and len(saved["trials"]) == 9 and saved["runs"][0]["command"] == "gonio bench bluesky"
    report = (tmp_path / "bluesky.md").read_text()
    assert "Target (c)" in report and "PASS (50.0%)" in report and "| 2 | bluesky |" in report
    assert "the fly scan 50.0%, the step scan 30.0%" in report


def test_a_slow_path_different_readings_or_a_missing_reading_fails(tmp_path):
    slow = bench.run(rate=0.0001, pairs=1, out=tmp_path / "slow",
                     timers=_timers({"acquire": [400.0], "bluesky": [100.0], "bluesky-fly": [150.0]}, []))
    assert slow["ratio"] == 0.375 and slow["target_passed"] is False
    assert "FAIL (37.5%)" in (tmp_path / "slow" / "bluesky.md").read_text()
    differ = bench.run(rate=0.0001, pairs=1, out=tmp_path / "differ",
                       timers=_timers({"acquire": [400.0], "bluesky": [390.0], "bluesky-fly": [390.0]}, [],
                                      bluesky_counts_off=True))
    assert differ["target_passed"] is False and not differ["trials"][1]["same_readings"]
    missing = bench.run(rate=0.0001, pairs=1, out=tmp_path / "missing",
                        timers=_timers({"acquire": [400.0], "bluesky": [390.0], "bluesky-fly": [390.0]}, [],
                                       incomplete="bluesky-fly"))
    assert missing["target_passed"] is False and not missing["trials"][2]["complete"]


def test_bench_command_bad_input_is_one_error_line(tmp_path, capsys):
    assert main(["bench", "bluesky", "--material", "no-such-material", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gonio: error:") and "no-such-material" in err[0]
    assert main(["bench", "bluesky", "--pairs", "0"]) == 2
    assert "--pairs: '0' is not an integer >= 1" in capsys.readouterr().err
    with pytest.raises(bench.common.BenchError, match="--pairs 0"):
        bench.run(pairs=0, out=tmp_path)
