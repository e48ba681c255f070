"""``gonio bench`` (gonio/cli/bench.py) and the benchmarks behind it.

The benches' slow reconstructions are replaced by fake trials in-process
(the full benches take hours; the lead runs them); the smoke tests run the
real command in a subprocess.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gonio import cli
from gonio.bench import common, generalisation, paper_blocks, paper_table
from gonio.reconstruction.paper import DEFAULT_PAPER_BLOCK

from cli_support import assert_one_line_error, run_gonio, strict_json

N_VALID_DARK_RED = 1111432


# --------------------------------------------------------------------------- bench: fakes


def fake_record(material, rate, method, seed=0, m1=None, m2=None):
    published = paper_table.PUBLISHED.get(material, {}).get(round(rate, 6), 40.0)
    fast = method == "fast"
    return {
        "render_psnr": m1 if m1 is not None else (50.0 if fast else 45.0) + 10 * rate,
        "paper_psnr": m2 if m2 is not None else published + (4.0 if fast else -1.0),
        "log_rmse": 0.01 if fast else 0.02,
        "samples": round(rate * N_VALID_DARK_RED),
        "seconds": 2.0 if fast else 40.0,
        "method": method, "rate": rate, "seed": seed, "noise": 0.0, "block": "10x10x10",
    }


class FakeTrial:
    """Stands in for run_trial; records calls, optionally interrupts after some."""

    def __init__(self, interrupt_after=None):
        self.calls = []
        self.interrupt_after = interrupt_after

    def __call__(self, reference, rate, seed=0, method="fast", progress=None, block=None, **_):
        if self.interrupt_after is not None and len(self.calls) >= self.interrupt_after:
            raise KeyboardInterrupt
        self.calls.append((reference, rate, seed, method, block))
        if progress is not None:
            progress(1.0)
        record = fake_record(reference, rate, method, seed)
        if block is not None:
            record["paper_block"] = "x".join(map(str, block))
        return record, None


def fake_memory():
    return {"peak_rss_bytes": 6e8, "before_reconstruction_rss_bytes": 2e8, "material": "dark-red-paint",
            "rate": 0.05, "method": "fast", "how": "fake"}


def _paper_table(tmp_path, trial, resume=False, **kwargs):
    options = dict(merl_dir=tmp_path, rates=[0.01, 0.05], seeds=1, materials=["dark-red-paint", "chrome-steel"],
                   out=tmp_path / "results", command="gonio bench paper-table (test)", resume=resume,
                   trial=trial, load=lambda name: name, memory_probe=fake_memory)
    options.update(kwargs)
    return paper_table.run(**options)


def test_paper_table_writes_both_files_and_checks_targets(tmp_path):
    trial = FakeTrial()
    data = _paper_table(tmp_path, trial)
    # 2 materials x 2 rates x 2 methods, then the speed check: 3 runs of each
    # method, alternating.
    assert len(trial.calls) == 8 + 6
    assert [c[3] for c in trial.calls[8:]] == ["fast", "paper"] * 3
    saved = strict_json((tmp_path / "results" / "paper_table.json").read_text())
    assert len(saved["trials"]) == 8
    assert saved["runs"][0]["command"] == "gonio bench paper-table (test)"
    for key in ("date", "platform", "cpu", "cores", "python", "numpy", "scipy"):
        assert saved["runs"][0][key]
    assert saved["speed"]["fast_median_seconds"] == 2.0 and saved["speed"]["speedup"] == 20.0
    status = {t["id"]: (t["passed"], t["complete"]) for t in data["targets"]}
    assert status == {"a": (True, False), "b": (True, False), "c": (True, False), "d": (True, True),
                      "e": (True, True)}
    md = (tmp_path / "results" / "paper_table.md").read_text()
    assert "Command: `gonio bench paper-table (test)`" in md
    assert "(a) **PASS (incomplete)**" in md and "(d) **PASS**" in md
    assert "| dark-red-paint | 5 % | 55.46 | 50.46 | 51.46 | +4.00 | -1.00 | 1 |" in md
    for title in ("## Metric 1", "## Metric 2", "## Metric 3", "## Reconstruction time", "## Speed check",
                  "## Peak memory"):
        assert title in md


def test_paper_table_interrupted_then_resumed(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        _paper_table(tmp_path, FakeTrial(interrupt_after=3))
    partial = strict_json((tmp_path / "results" / "paper_table.json").read_text())
    assert len(partial["trials"]) == 3 and partial["speed"] is None
    assert "**Partial results**: 3 of 8" in (tmp_path / "results" / "paper_table.md").read_text()

    trial = FakeTrial()
    data = _paper_table(tmp_path, trial, resume=True)
    assert len(trial.calls) == 5 + 6  # only what was left, and the speed check
    assert len(data["trials"]) == 8 and len(data["runs"]) == 2
    assert len({paper_table.trial_key(t) for t in data["trials"]}) == 8

    trial = FakeTrial()
    _paper_table(tmp_path, trial, resume=True)
    assert trial.calls == []  # nothing left to do


def _complete_data(**changes):
    trials = [fake_record(m, r, method) | {"material": m}
              for m in common.SEED_MATERIALS for r in common.PROTOCOL_RATES for method in ("fast", "paper")]
    data = {"config": {"materials": list(common.SEED_MATERIALS), "rates": list(common.PROTOCOL_RATES), "seeds": 1},
            "trials": trials, "runs": [common.machine_header("test")],
            "speed": {"material": "dark-red-paint", "rate": 0.05, "fast_seconds": [2.0, 2.1, 1.9],
                      "fast_median_seconds": 2.0, "paper_seconds": 60.0, "paper_source": "test", "speedup": 30.0},
            "memory": fake_memory()}
    data.update(changes)
    return data


def _passed(data):
    return {t["id"]: t["passed"] for t in paper_table.check_targets(data)}


def test_targets_all_pass_on_complete_good_data():
    data = _complete_data()
    targets = paper_table.check_targets(data)
    assert all(t["passed"] and t["complete"] for t in targets)
    assert "All targets: **PASS**" in paper_table.render_markdown(data)


def test_each_target_can_fail():
    data = _complete_data()
    cell = next(t for t in data["trials"] if t["material"] == "chrome-steel" and t["rate"] == 0.5
                and t["method"] == "fast")
    cell["paper_psnr"] = 48.0  # below the published 48.99
    assert _passed(data) == {"a": False, "b": True, "c": True, "d": True, "e": True}

    data = _complete_data()
    for t in data["trials"]:
        if t["method"] == "fast" and t["rate"] == 0.025:
            t["paper_psnr"] -= 2.0  # still above published, but the mean margin is 2 dB
    assert _passed(data) == {"a": True, "b": False, "c": True, "d": True, "e": True}

    data = _complete_data()
    for t in data["trials"]:
        if t["material"] == "gold-paint" and t["rate"] == 0.01 and t["method"] == "paper":
            t["render_psnr"] = 48.0  # fast 50.1 is above paper, but not by 3 dB
    assert _passed(data)["c"] is False

    data = _complete_data()
    for t in data["trials"]:
        if t["rate"] == 0.5 and t["method"] == "paper":
            t["render_psnr"] = 60.0  # paper better than fast at a high rate
    assert _passed(data)["c"] is False

    data = _complete_data()
    data["speed"] |= {"fast_median_seconds": 6.0, "speedup": 10.0}
    assert _passed(data)["d"] is False
    data["speed"] |= {"fast_median_seconds": 4.0, "speedup": 9.0}
    assert _passed(data)["d"] is False

    data = _complete_data(memory=fake_memory() | {"peak_rss_bytes": 1.6e9})
    assert _passed(data)["e"] is False
    assert "All targets: **FAIL**" in paper_table.render_markdown(data)


def test_inf_survives_the_json_round_trip(tmp_path):
    data = _complete_data()
    data["trials"][0]["render_psnr"] = math.inf
    files = common.ResultFiles(tmp_path, "x")
    files.write(data, "report")
    loaded = strict_json(files.json.read_text())
    assert loaded["trials"][0]["render_psnr"] is None
    assert common.restore_trial(loaded["trials"][0])["render_psnr"] == math.inf


def test_bench_paper_table_command_in_process(tmp_path, monkeypatch, capsys):
    trial = FakeTrial()
    monkeypatch.setattr(paper_table, "run_trial", trial)
    monkeypatch.setattr(paper_table, "measure_peak_memory", lambda path: fake_memory())
    monkeypatch.setattr(common, "table_path", lambda name, folder, **_: folder / f"{name}.binary")
    monkeypatch.setattr(common, "load_table", lambda name, folder, **_: name)
    status = cli.main(["bench", "paper-table", "--materials", "dark-red-paint", "--rates", "0.05",
                       "--merl-dir", str(tmp_path), "--out", str(tmp_path / "out")])
    assert status == 0
    out = capsys.readouterr().out
    assert "(d) PASS" in out and "paper_table.md" in out
    saved = strict_json((tmp_path / "out" / "paper_table.json").read_text())
    assert saved["runs"][0]["command"].startswith("gonio bench paper-table --materials dark-red-paint")
    assert [(t["material"], t["rate"], t["method"]) for t in saved["trials"]] == [
        ("dark-red-paint", 0.05, "fast"), ("dark-red-paint", 0.05, "paper")]


def test_bench_paper_blocks_command_in_process(tmp_path, monkeypatch, capsys):
    trial = FakeTrial()
    monkeypatch.setattr(paper_blocks, "run_trial", trial)
    monkeypatch.setattr(common, "table_path", lambda name, folder, **_: folder / f"{name}.binary")
    monkeypatch.setattr(common, "load_table", lambda name, folder, **_: name)
    default = "x".join(map(str, DEFAULT_PAPER_BLOCK))
    status = cli.main(["bench", "paper-blocks", "--materials", "dark-red-paint", "--blocks", "8x8x8", default,
                       "--merl-dir", str(tmp_path), "--out", str(tmp_path)])
    assert status == 0
    assert [(c[3], c[4]) for c in trial.calls] == [("paper", (8, 8, 8)), ("paper", DEFAULT_PAPER_BLOCK)]
    md = (tmp_path / "paper_blocks.md").read_text()
    assert f"| {default} (default) |" in md and "| 8x8x8 |" in md
    assert len(strict_json((tmp_path / "paper_blocks.json").read_text())["trials"]) == 2


def test_paper_blocks_refuses_blocks_too_large_for_memory():
    with pytest.raises(common.BenchError, match="30x30x30"):
        paper_blocks.check_block((30, 30, 30))


def test_bench_unknown_material_is_a_one_line_error(tmp_path):
    result = run_gonio("bench", "paper-table", "--materials", "no-such-material", "--merl-dir", tmp_path,
                       "--out", tmp_path / "out")
    assert_one_line_error(result, "no-such-material")
    assert not (tmp_path / "out").exists()  # refused before anything ran


# --------------------------------------------------------------------------- bench: real


def test_generalisation_smoke(tmp_path):
    result = run_gonio("bench", "generalisation", "--db", "nielsen", "--limit", "1", "--cache", tmp_path / "cache",
                       "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    names = common.list_materials("nielsen")
    assert (tmp_path / "cache" / "nielsen" / f"{names[0]}.binary").is_file()
    saved = strict_json((tmp_path / "out" / "generalisation.json").read_text())
    (record,) = saved["trials"]
    assert record["material"] == names[0] and record["method"] == "fast" and record["rate"] == 0.05
    # 2 dB under this trial's own figure (the committed generalisation bench has no nielsen set; measured
    # once, deterministic): bindercover 66.07 dB Metric 1, 61.78 dB Metric 2
    assert record["render_psnr"] > 64.0 and record["paper_psnr"] > 59.7
    assert saved["summary"]["nielsen"]["materials"] == 1
    md = (tmp_path / "out" / "generalisation.md").read_text()
    assert "## Summary" in md and names[0] in md


def test_generalisation_report_from_fake_records(tmp_path):
    data = {"config": {"dbs": ["merl"], "rate": 0.05, "seed": 0, "method": "fast", "limit": None,
                       "materials": {"merl": [f"m{i}" for i in range(8)]}, "cache": "c"},
            "runs": [common.machine_header("test")],
            "trials": [{"db": "merl", "material": f"m{i}", "render_psnr": 35.0 + 2 * i, "paper_psnr": 40.0,
                        "log_rmse": 0.01, "seconds": 3.0 + i} for i in range(7)]}
    summary = generalisation.summarise(data)["merl"]
    assert summary["materials"] == 7 and summary["expected"] == 8
    assert (summary["render_psnr_min"], summary["render_psnr_median"], summary["render_psnr_max"]) == (35, 41, 47)
    assert summary["under_40_db"] == 3
    assert summary["worst"] == ["m0", "m1", "m2", "m3", "m4"]
    assert summary["seconds_median"] == 6.0
    md = generalisation.render_markdown(data)
    assert "**Partial results**: 7 of 8" in md


def test_memory_probe_measures_a_fresh_process(merl_file):
    probe = paper_table.measure_peak_memory(merl_file("dark-red-paint"))
    assert 0 < probe["before_reconstruction_rss_bytes"] <= probe["peak_rss_bytes"]
    assert probe["peak_rss_bytes"] < 8e9


def test_sim_quality_reports_every_target_and_resumes(tmp_path):
    from gonio.bench import sim_quality

    calls = []

    def runner(material, rate, options=()):
        name = "default demo" if material is None else Path(str(material)).stem
        calls.append(" ".join([name, *map(str, options)]))
        psnr = 41.5 if "dark-red" in name else 38.0
        if "--drift" in options:
            psnr -= 0.4
        if "--exposure" in options and "10" in options:
            psnr -= 3.0
        seconds = 40.0 + calls.count("default demo")
        return {"render_psnr": psnr, "paper_psnr": psnr + 1, "log_rmse": 0.05, "readings": 100, "planned": 120,
                "seconds": seconds, "readings_per_s": 800.0, "material": "glossy-plastic",
                "estimated_render_psnr": psnr + (2.5 if name == "glossy-plastic" else 0.5),
                "rig_seconds": 5.0 * 3600, "timings": {"setup": 4.0, "acquisition": 30.0,
                                                       "final_reconstruction": 4.5}}

    def trialer(material, rate, budget):
        name = Path(str(material)).stem
        calls.append(f"trial {name} {budget:g}")
        return {"render_psnr": (36.0 if name == "chrome-steel" else 38.0) + budget, "rig_hours": 5.0 * budget}

    for name in ("dark-red-paint", "chrome-steel", "maroon-plastic"):
        (tmp_path / f"{name}.binary").write_bytes(b"")  # table_path only checks the file is there
    policies = (("fixed 10 ms", ("--exposure", "10")), ("auto (default)", ()))
    options = dict(merl_dir=tmp_path, materials=["chrome-steel", "dark-red-paint", "glossy-plastic"],
                   out=tmp_path / "results", command="gonio bench sim-quality (test)", runner=runner,
                   reach=lambda material, rate: {"all_cells_psnr": 50.0, "reachable_only_psnr": 39.5,
                                                 "reachable_share": 0.79},
                   planner=lambda rate, opts: 16000.0 if opts else 18000.0, policies=policies,
                   drift_materials=["dark-red-paint"], prepare=lambda: None,
                   budgets=(1.15, 3.0), budget_materials=["chrome-steel", "dark-red-paint"], trialer=trialer)
    data = sim_quality.run(**options, demo_runs=3)
    assert calls == ["chrome-steel", "dark-red-paint", "glossy-plastic",  # built-ins go by name
                     "dark-red-paint --drift 0.05", "maroon-plastic --exposure 10", "maroon-plastic",
                     "trial chrome-steel 1.15", "trial chrome-steel 3", "trial dark-red-paint 1.15",
                     "trial dark-red-paint 3", "default demo", "default demo", "default demo"]
    targets = data["targets"]
    assert targets["dark_red"]["passed"] is True and targets["dark_red"]["value"] == 41.5
    assert targets["gap"]["passed"] is True and targets["gap"]["value"] == 1.5  # 39.5 - 38.0, chrome-steel first
    assert targets["estimate"]["passed"] is False and targets["estimate"]["worst_material"] == "glossy-plastic"
    assert targets["time_ratio"]["passed"] is True and targets["time_ratio"]["value"] == 18000.0 / 16000.0
    assert targets["drift"]["passed"] is True and abs(targets["drift"]["value"] + 0.4) < 1e-9
    assert targets["demo_time"] == {**targets["demo_time"], "median": 42.0, "max": 43.0, "runs": 3, "passed": True}
    md = (tmp_path / "results" / "sim_quality.md").read_text()
    assert ("| dark-red-paint | fast | 100 / 120 | 41.50 | 42.50 | 0.0500 | 50.00 | 39.50 | – | -2.00 | 42.00 "
            "| +0.50 |") in md
    assert "| glossy-plastic | fast | 100 / 120 | 38.00 |" in md and "+2.50 | 5.00 |" in md
    assert "| fixed 10 ms | --exposure 10 | 4.44 | 1.000 | 5.00 | 35.00 |" in md
    assert "| auto (default) | (none) | 5.00 | 1.125 |" in md
    assert "| 2 | glossy-plastic | 100 | 42.0 | 4.0 | 30.0 | 800 | 4.5 |" in md
    assert "PASS (median 42.0 s, slowest 43.0 s, 3 runs)" in md
    # the budget study: gap = the reachable ceiling (39.5) - the trial's Metric 1
    assert "| chrome-steel | 39.50 | 37.15 (+2.35) | 39.00 (+0.50) |" in md
    assert "| rig hours | – | 5.75 | 15.00 |" in md
    assert "- budget 1.15x: 1 of 2 within 2 dB of the ceiling; worst gap +2.35 dB" in md
    assert "- budget 3x: 2 of 2 within 2 dB" in md
    assert "worst +2.50 dB (glossy-plastic)" in md and "FAIL" in md
    calls.clear()
    sim_quality.run(**options, resume=True, demo_runs=3)
    assert calls == []  # all recorded already
    data = sim_quality.run(**options, resume=True, demo_runs=4)
    assert calls == ["default demo"] and len(data["demo_timing"]) == 4


def test_sim_quality_targets_fail_when_missed(tmp_path):
    from gonio.bench import sim_quality_report as report

    data = {"config": {"rate": 0.05}, "results": [{"material": "dark-red-paint", "render_psnr": 39.9,
                                                   "reachable_only_psnr": 42.5}]}
    assert report.check_target(data)["passed"] is False
    assert report.check_gap(data)["passed"] is False and abs(report.check_gap(data)["value"] - 2.6) < 1e-9
    assert report.check_estimate(data)["passed"] is None  # no estimate: not measured, never a pass
    assert report.check_demo_time(data)["passed"] is None  # not timed: no verdict
    data["demo_timing"] = [{"seconds": 41.0}, {"seconds": 60.5}, {"seconds": 44.0}]
    timing = report.check_demo_time(data)
    assert timing["passed"] is False and timing["median"] == 44.0 and timing["max"] == 60.5  # one slow run fails


def test_service_bench_judges_the_medians_over_its_pairs(tmp_path):
    from gonio.bench import service

    rates = iter([1000.0, 950.0,   # pair 1: 95 %
                  1200.0, 960.0,   # pair 2: 80 %
                  1100.0, 990.0])  # pair 3: 90 %: the median pair
    p99s = iter([5.0, 20.0, 5.0, 80.0, 5.0, 30.0])

    def measurer(*, material, rate, pollers, interval, streams):
        return {"readings_per_s": next(rates), "poll_p50_ms": 1.0, "poll_p99_ms": next(p99s), "poll_max_ms": 90.0,
                "poll_p99_reconstructing_ms": 10.0, "poll_p99_final_ms": 12.0, "polls_acquiring": 400,
                "poll_failures": 0, "cpu_service": 0.5, "cpu_simulator": 0.2, "cpu_bench": 0.1,
                "stream_lag_p50_ms": 3.0 if streams else None, "stream_lag_max_ms": 9.0 if streams else None,
                "stream_events_missed": 0, "streams_failed": 0, "metrics": {"render_psnr": 40.5},
                "planned": 43864, "readings": 43864, "online_reconstructions": 5,
                "online_reconstruction_seconds": 18.0, "pollers": pollers, "streams": streams,
                "load_average_at_start": "0.5 0.5 0.5", "stream_events": 100, "stream_progress_events": 50,
                "acquisition_seconds": 40.0, "final_seconds": 8.0}

    data = service.run(pairs=3, out=tmp_path, command="gonio bench service (test)", measurer=measurer)
    assert [round(p["rate_ratio"], 3) for p in data["pairs"]] == [0.95, 0.8, 0.9]
    assert abs(data["rate_ratio"] - 0.9) < 1e-12 and data["ratio_passed"] is True
    assert data["loaded"]["readings_per_s"] == 990.0  # the detailed figures are the median pair's
    assert data["medians"]["loaded_poll_p99_ms"] == 30.0 and data["poll_passed"] is True  # one bad pair of three
    assert data["target_passed"] is True
    md = (tmp_path / "service.md").read_text()
    assert "| median | 1100 | 960 | 90.0 % | 30.0 |" in md
    assert "| 2 | 1200 | 960 | 80.0 % | 80.0 |" in md


def test_service_bench_fails_on_a_median_under_the_target(tmp_path):
    from gonio.bench import service

    pairs = [{"unloaded": {"readings_per_s": 1000.0}, "loaded": {"readings_per_s": 850.0, "poll_failures": 0},
              "streams_passed": True}] * 3
    medians = {"rate_ratio": 0.85, "unloaded_readings_per_s": 1000.0, "loaded_readings_per_s": 850.0,
               "loaded_poll_p99_ms": 12.0}
    verdict = service.median_verdicts(pairs, medians)
    assert verdict["ratio_passed"] is False and verdict["target_f_passed"] is False and verdict["poll_passed"]


def test_a_failing_demo_run_names_its_material_and_options(tmp_path):
    """demo_run's options may hold numbers (the drift): a failure still says what was run."""
    from gonio.bench import common, sim_quality

    missing = tmp_path / "missing.binary"
    with pytest.raises(common.BenchError, match=r"gonio demo on .*missing\.binary --drift 0\.05 failed \(status"):
        sim_quality.demo_run(missing, 0.05, options=("--drift", 0.05), workdir=tmp_path)
