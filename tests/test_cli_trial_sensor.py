"""``gonio trial --sensor ...`` (gonio/cli/tables.py): the rig's noise offline, run as a user runs it."""

import pytest

from cli_support import assert_one_line_error, run_gonio, strict_json


def test_sensor_trial_with_auto_exposure_on_the_reachable_cells():
    result = run_gonio("trial", "--builtin", "fabric", "--rate", "0.02", "--sensor", "default",
                       "--exposure", "auto", "--max-exposure-ms", "200", "--reachable-only", "--json")
    assert result.returncode == 0, result.stderr
    record = strict_json(result.stdout)
    assert record["exposure"] == "auto" and record["weighted"] is True
    assert 0 < record["mean_exposure_ms"] <= 200
    assert 0.5 < record["measured_share"] < 1
    assert 0 < record["median_sigma"] < 0.05
    assert record["render_psnr"] > 30


def test_sensor_trial_at_the_ideal_exposure_measures_every_sampled_cell():
    result = run_gonio("trial", "--builtin", "fabric", "--rate", "0.02", "--sensor", "default",
                       "--exposure", "ideal", "--max-exposure-ms", "200", "--method", "fast", "--json")
    assert result.returncode == 0, result.stderr
    record = strict_json(result.stdout)
    assert record["exposure"] == "ideal" and "measured_share" not in record and "rig_hours" not in record
    assert 0 < record["mean_exposure_ms"] <= 200
    assert record["samples"] == round(0.02 * 1_111_432)


def test_sensor_trial_ignoring_the_noise_says_so():
    result = run_gonio("trial", "--builtin", "fabric", "--rate", "0.02", "--sensor", "default",
                       "--exposure", "5", "--ignore-noise")
    assert result.returncode == 0, result.stderr
    assert "sensor default at 5 ms, noise ignored" in result.stdout.splitlines()[0]


@pytest.mark.parametrize("flags, words", [
    (["--exposure", "10"], "--exposure needs --sensor"),
    (["--ignore-noise"], "--ignore-noise needs --sensor"),
    (["--sensor", "default", "--noise", "0.01"], "either --noise or --sensor"),
    (["--sensor", "default", "--method", "paper"], "--method fast"),
    (["--sensor", "default", "--exposure", "10", "--max-exposure-ms", "50"], "caps --exposure auto"),
    (["--sensor", "default", "--exposure", "soon"], "is not 'auto', 'ideal' or a number of ms"),
    (["--sensor", "default", "--exposure", "0"], "outside (0, 60000]"),
    (["--sensor", "default", "--exposure", "auto", "--max-exposure-ms", "-1"], "max exposure"),
    (["--sensor", "lab"], "invalid choice"),
])
def test_sensor_flag_errors_are_one_line(flags, words):
    assert_one_line_error(run_gonio("trial", "--builtin", "fabric", "--rate", "0.02", *flags), words)
