"""gonio bench prior-speed: alternating runs, medians, the 13 (e) verdict and its report (fake timer, in process).

The real bench (the six seed materials, a few minutes) is run by hand:
``gonio bench prior-speed``; here the timer is replaced so the bookkeeping
is checked quickly, and the command's bad input is one error line.
"""

from __future__ import annotations

import json

import pytest

from gonio.bench import prior_speed as bench
from gonio.cli import main


def _timer(seconds, calls):
    """A timer giving ``seconds[(material, method)]`` (``(material, reach, method)`` for another reach than
    all) in turn, recording what ran in which order."""
    def timer(method, sample):
        material, reach = sample
        key = (material, method) if reach == "all" else (material, reach, method)
        calls.append(key)
        return seconds[key].pop(0)
    return timer


def test_runs_alternate_and_the_verdict_is_on_the_medians(tmp_path):
    calls = []
    seconds = {("a", "fast"): [2.0, 2.2, 2.1], ("a", "prior"): [1.9, 2.3, 2.0],
               ("b", "fast"): [3.0, 3.1, 2.9], ("b", "prior"): [3.2, 2.9, 2.7]}
    data = bench.run(materials=("a", "b"), repeats=3, reaches=("all",), out=tmp_path, timer=_timer(seconds, calls))
    assert calls[:6] == [("a", "fast"), ("a", "prior"), ("a", "prior"), ("a", "fast"), ("a", "fast"), ("a", "prior")]
    assert data["fast_median_s"] == pytest.approx(2.55) and data["prior_median_s"] == pytest.approx(2.5)
    assert {"material": "b", "reach": "all", "fast": 3.0, "prior": 2.9} in data["per_material"]
    assert data["target_passed"] is True and data["ratio"] == pytest.approx(2.5 / 2.55)
    saved = json.loads((tmp_path / "prior_speed.json").read_text())
    assert len(saved["trials"]) == 12 and saved["runs"][0]["command"] == "gonio bench prior-speed"
    report = (tmp_path / "prior_speed.md").read_text()
    assert "| a | all | 2.10 | 2.00 | 0.952 |" in report and "PASS (0.980x)" in report and "not met" in report


def test_the_reachable_sample_is_timed_beside_and_the_verdict_stays_on_all_cells(tmp_path):
    calls = []
    seconds = {("a", "fast"): [2.0], ("a", "prior"): [1.9],
               ("a", "reachable", "fast"): [2.0], ("a", "reachable", "prior"): [2.4]}
    data = bench.run(materials=("a",), repeats=1, out=tmp_path, timer=_timer(seconds, calls))
    assert calls == [("a", "fast"), ("a", "prior"), ("a", "reachable", "fast"), ("a", "reachable", "prior")]
    assert data["reaches"]["reachable"]["ratio"] == pytest.approx(1.2)
    assert data["judged_reach"] == "all" and data["target_passed"] is True
    report = (tmp_path / "prior_speed.md").read_text()
    assert "| reachable | 2.00 | 2.40 | 1.200 |" in report and "PASS (0.950x)" in report


def test_a_slower_combined_method_fails(tmp_path):
    seconds = {("a", "fast"): [2.0], ("a", "prior"): [2.1]}
    data = bench.run(materials=("a",), repeats=1, reaches=("all",), out=tmp_path, timer=_timer(seconds, []))
    assert data["target_passed"] is False and "FAIL (1.050x)" in (tmp_path / "prior_speed.md").read_text()


def test_bench_command_bad_input_is_one_error_line(tmp_path, capsys):
    assert main(["bench", "prior-speed", "--materials", "no-such-material", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gonio: error:") and "no-such-material" in err[0]
    assert main(["bench", "prior-speed", "--repeats", "0"]) == 2
    assert "--repeats: '0' is not an integer >= 1" in capsys.readouterr().err
    with pytest.raises(bench.common.BenchError, match="--repeats 0"):
        bench.run(repeats=0, out=tmp_path, timer=_timer({}, []))
    with pytest.raises(bench.common.BenchError, match="--reach sideways"):
        bench.run(reaches=("sideways",), out=tmp_path, timer=_timer({}, []))
    assert main(["bench", "prior-speed", "--reach", "sideways"]) == 2
