"""``gonio rig`` (gonio/cli/rig.py; ``gonio plan`` is tested in test_plan.py, ``gonio sim`` in test_sim.py)."""

from __future__ import annotations

from cli_support import assert_one_line_error, run_gonio, strict_json


def test_rig_reports_the_reference_rigs_reach():
    result = run_gonio("rig", "--json")
    assert result.returncode == 0, result.stderr
    cells = strict_json(result.stdout)["cells"]
    assert cells["valid"] == 1_111_432
    assert cells["reachable"] + cells["unreachable"] == cells["valid"]
    assert cells["grazing"] + cells["blocked"] + cells["azimuth_range"] == cells["unreachable"]
    assert 0 < cells["unreachable"] < cells["valid"]


def test_rig_with_a_broken_file_is_a_one_line_error(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text('name = "x"\n')
    result = run_gonio("rig", "--rig", bad)
    assert_one_line_error(result, "settle_time")
