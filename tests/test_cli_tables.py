"""``gonio render``, ``gonio eval`` and ``gonio trial`` (gonio/cli/tables.py), run as a user runs them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gonio.reconstruction.merl import HEADER_BYTES, read_merl, write_merl

from cli_support import assert_one_line_error, run_gonio, strict_json

N_VALID_DARK_RED = 1111432


def test_render_writes_a_png(merl_file, tmp_path):
    out = tmp_path / "spheres.png"
    result = run_gonio("render", merl_file("dark-red-paint"), "-o", out)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    with Image.open(out) as image:
        assert image.width > 3 * 256


# --------------------------------------------------------------------------- eval


def test_eval_table_with_itself_is_null_null_zero(merl_file):
    path = merl_file("dark-red-paint")
    result = run_gonio("eval", path, path, "--json")
    assert result.returncode == 0, result.stderr
    assert strict_json(result.stdout) == {"render_psnr": None, "paper_psnr": None, "log_rmse": 0.0}


def test_eval_against_twice_the_table_gives_the_reference_figures(merl_file, merl_table, tmp_path):
    doubled = tmp_path / "x2.binary"
    write_merl(doubled, merl_table("dark-red-paint") * 2)
    result = run_gonio("eval", merl_file("dark-red-paint"), doubled, "--json")
    assert result.returncode == 0, result.stderr
    values = strict_json(result.stdout)
    assert set(values) == {"render_psnr", "paper_psnr", "log_rmse"}
    assert values["render_psnr"] == pytest.approx(21.50, abs=0.01)
    assert values["paper_psnr"] == pytest.approx(22.55, abs=0.01)
    assert values["log_rmse"] == pytest.approx(0.0750, abs=0.0005)

    human = run_gonio("eval", merl_file("dark-red-paint"), doubled)
    assert human.returncode == 0
    lines = human.stdout.splitlines()
    assert lines[0] == f"render PSNR (metric 1)  {values['render_psnr']:.2f} dB"
    assert lines[1].startswith("paper PSNR (metric 2)") and lines[1].endswith(f"{values['paper_psnr']:.2f} dB")
    assert lines[2].startswith("log RMSE (metric 3)") and lines[2].endswith(f"{values['log_rmse']:.4f}")


# --------------------------------------------------------------------------- trial


def test_trial_fast_at_5_percent(merl_file, tmp_path):
    out, png = tmp_path / "rec.binary", tmp_path / "rec.png"
    result = run_gonio("trial", merl_file("dark-red-paint"), "--rate", "0.05", "--method", "fast",
                       "--json", "-o", out, "--png", png)
    assert result.returncode == 0, result.stderr
    record = strict_json(result.stdout)  # stdout is pure JSON, progress (if any) on stderr
    # 2 dB under benchmarks/results/paper_table.json: fast, dark-red-paint, 5 %, seed 0: 67.33 / 62.26 dB
    assert record["render_psnr"] > 65.3 and record["paper_psnr"] > 60.2
    assert record["samples"] == round(0.05 * N_VALID_DARK_RED)
    assert record["method"] == "fast" and record["rate"] == 0.05 and record["seed"] == 0
    assert record["noise"] == 0.0
    assert 0 < record["seconds"] < 120
    assert {"paper_psnr", "log_rmse"} <= set(record)
    table = read_merl(out)
    assert table.shape == (90, 90, 180, 3)
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_trial_with_noise_reports_it_and_scores_against_the_clean_table(merl_file):
    result = run_gonio("trial", merl_file("dark-red-paint"), "--rate", "1%", "--noise", "0.02",
                       "--seed", "3", "--json")
    assert result.returncode == 0, result.stderr
    record = strict_json(result.stdout)
    assert record["noise"] == 0.02 and record["seed"] == 3 and record["rate"] == 0.01
    assert record["samples"] == round(0.01 * N_VALID_DARK_RED)
    # 2 dB under this trial's own figure (no bench has it; measured once, deterministic for the seed):
    # 55.24 dB Metric 1, 54.49 dB Metric 2
    assert 53.2 < record["render_psnr"] < math.inf and record["paper_psnr"] > 52.4


def test_trial_on_a_builtin_material_needs_no_file(tmp_path):
    png = tmp_path / "trial.png"
    result = run_gonio("trial", "--builtin", "glossy-plastic", "--rate", "0.05", "--png", png)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("glossy-plastic: fast, 5 % sampling")
    assert "render PSNR (metric 1)" in result.stdout and png.is_file()


def test_trial_needs_exactly_one_reference(tmp_path):
    assert_one_line_error(run_gonio("trial", "--rate", "0.05"), "REFERENCE.binary or --builtin")
    assert_one_line_error(run_gonio("trial", tmp_path / "x.binary", "--builtin", "fabric", "--rate", "0.05"),
                          "REFERENCE.binary or --builtin")


def test_trial_noise_is_relative_gaussian_seeded_by_seed(merl_table):
    from gonio.reconstruction.trial import sample_reference

    reference = merl_table("dark-red-paint")
    _, cells, clean = sample_reference(reference, 0.01, seed=4)
    _, cells2, noisy = sample_reference(reference, 0.01, seed=4, noise=0.1)
    np.testing.assert_array_equal(cells, cells2)
    factor = np.random.default_rng(4).standard_normal(clean.shape)
    np.testing.assert_allclose(noisy, clean * (1 + 0.1 * factor))


# --------------------------------------------------------------------------- errors


def _truncated(tmp_path):
    path = tmp_path / "short.binary"
    path.write_bytes(np.array([90, 90, 180], "<i4").tobytes() + b"\0" * (1000 - HEADER_BYTES))
    return path


def test_truncated_file_is_a_one_line_error(tmp_path, merl_file):
    short = _truncated(tmp_path)
    assert_one_line_error(run_gonio("eval", short, short), "short.binary", "too short")
    assert_one_line_error(run_gonio("trial", short, "--rate", "0.05"), "short.binary", "too short")
    assert_one_line_error(run_gonio("render", short, "-o", tmp_path / "x.png"), "too short")


def test_missing_file_is_a_one_line_error(tmp_path):
    missing = tmp_path / "nope.binary"
    assert_one_line_error(run_gonio("eval", missing, missing), "nope.binary", "no such file")
    assert_one_line_error(run_gonio("trial", missing, "--rate", "0.05"), "nope.binary", "no such file")


@pytest.mark.parametrize("rate", ["0", "1.5", "-0.1", "abc", "nan", "200%"])
def test_bad_rate_is_a_one_line_error(tmp_path, rate):
    # The rate is checked before the table is read, so no table is needed.
    result = run_gonio("trial", tmp_path / "any.binary", "--rate", rate)
    assert_one_line_error(result, "--rate", "(0, 1]")


def test_unwritable_output_fails_before_reconstructing(tmp_path):
    short = _truncated(tmp_path)  # never read: the output check comes first
    result = run_gonio("trial", short, "--rate", "0.05", "-o", tmp_path / "no" / "such" / "dir.binary")
    assert_one_line_error(result, "does not exist")
