"""The learned prior: training from a stream, its file, the pca and prior methods, and the commands.

A small prior trained here on the built-in materials (and, for the CLI, on
the eight shipped Nielsen fits) stands in for the default one, whose
training over 94 MERL fits takes minutes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from gonio.devices.rig_model import RigModel
from gonio.reconstruction.geometry import geometric_valid_mask
from gonio.reconstruction.materials import BUILTIN, builtin_table
from gonio.reconstruction.metrics import render_psnr
from gonio.reconstruction.prior import Prior, PriorError, train_prior, valid_position
from gonio.reconstruction.prior_store import choose_method, default_prior_path
from gonio.reconstruction.reconstruct import MISSING, reconstruct
from gonio.reconstruction.trial import run_trial, sample_reference

NAMES = tuple(BUILTIN)


@pytest.fixture(scope="module")
def tables():
    return {name: builtin_table(name) for name in NAMES}


@pytest.fixture(scope="module")
def prior(tables):
    return train_prior((tables[name] for name in NAMES), [f"builtin/{n}" for n in NAMES], components=6)


@pytest.fixture(scope="module")
def prior_file(prior, tmp_path_factory):
    return prior.save(tmp_path_factory.mktemp("prior") / "small.npz")


def _gonio(*args, env=None, check=True):
    result = subprocess.run([sys.executable, "-P", "-m", "gonio", *map(str, args)], capture_output=True,
                            text=True, env={**os.environ, **(env or {})}, timeout=600)
    if check and result.returncode != 0:
        raise AssertionError(f"gonio {' '.join(map(str, args))} failed ({result.returncode}): {result.stderr}")
    return result


# --------------------------------------------------------------------------- training and the file


def test_training_records_what_it_saw_and_the_basis_is_orthonormal(prior):
    assert prior.trained_on == tuple(f"builtin/{n}" for n in NAMES)
    assert prior.n_components == 6 and prior.mapping == "log"
    gram = prior.components.astype(np.float64) @ prior.components.T.astype(np.float64)
    np.testing.assert_allclose(gram, np.eye(6), atol=1e-4)
    assert np.all(np.diff(prior.variances) <= 0) and np.all(prior.variances > 0)
    assert np.all(prior.residual >= 0)


def test_a_training_material_is_explained_by_its_own_prior(prior, tables):
    # Each built-in's channels are samples of the prior: its fit from 1 % of its cells is close (not exact: the
    # readings' log offset differs from the training one, and the ridge pulls towards the mean).
    reference = tables["rough-metal"]
    record, _ = run_trial(reference, 0.01, method="pca", prior=prior)
    assert record["render_psnr"] > 40


def test_training_refuses_bad_streams(tables):
    one = tables["fabric"]
    with pytest.raises(PriorError, match="2 tables for 3 names"):
        train_prior(iter([one, one]), ["a", "b", "c"], components=2)
    with pytest.raises(PriorError, match="more tables than the 2 names"):
        train_prior(iter([one, one, one]), ["a", "b"], components=2)
    bad = one.copy()
    bad[45, 10, 3, 1] = np.nan
    with pytest.raises(PriorError, match="training table 1 holds NaN"):
        train_prior(iter([one, bad]), ["a", "b"], components=2)
    with pytest.raises(PriorError, match="keep between 1 and 5"):
        train_prior(iter([one, one]), ["a", "b"], components=6)
    with pytest.raises(PriorError, match="shape"):
        train_prior(iter([one[:10], one]), ["a", "b"], components=2)


def test_prior_file_round_trip_and_damaged_files(prior, prior_file, tmp_path):
    loaded = Prior.load(prior_file)
    np.testing.assert_array_equal(loaded.components, prior.components)
    assert loaded.trained_on == prior.trained_on and loaded.mapping == prior.mapping
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(prior_file.read_bytes()[: prior_file.stat().st_size // 2])
    with pytest.raises(PriorError, match="not a gonio prior file"):
        Prior.load(truncated)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(PriorError, match="not an .npz archive"):
        Prior.load(text)
    other = tmp_path / "other.npz"
    np.savez(other, format_version=np.int64(1), reference=np.zeros(3), mean=np.zeros(3),
             components=np.zeros((1, 3)), variances=np.ones(1), residual=np.zeros(3), epsilon=1e-3,
             trained_on=np.array(["x"]))
    with pytest.raises(PriorError, match="wrong shape"):
        Prior.load(other)
    with pytest.raises(PriorError, match="no such file"):
        Prior.load(tmp_path / "absent.npz")


def test_truncated_prior_moves_the_dropped_variance_into_the_residual(prior):
    small = prior.truncated(2)
    assert small.n_components == 2
    assert np.all(small.residual >= prior.residual - 1e-6)
    with pytest.raises(PriorError, match="cannot keep 7"):
        prior.truncated(7)


# --------------------------------------------------------------------------- the methods


@pytest.mark.parametrize("method", ["pca", "prior"])
def test_methods_give_a_finite_table_that_keeps_exact_readings(prior, tables, method):
    valid, cells, values = sample_reference(tables["glossy-plastic"], 0.01, seed=2)
    table = reconstruct(cells, values, method=method, prior=prior, valid=valid)
    assert np.all(np.isfinite(table))
    assert np.all(table[valid] >= 0)
    np.testing.assert_array_equal(table[~valid], np.broadcast_to(MISSING, table[~valid].shape))
    np.testing.assert_allclose(table.reshape(-1, 3)[cells], values)


def test_pca_fits_as_many_scaled_components_as_readings(prior, tables):
    # Nielsen's reference fit: n readings fit the leading n components, scaled by their training standard
    # deviations, so the ridge costs a component the database barely varies along more.
    from gonio.reconstruction.prior_fit import pca_coefficients
    from gonio.reconstruction.transforms import log_offsets

    valid, cells, values = sample_reference(tables["rough-metal"], 0.01, seed=3)
    eps = log_offsets(values)
    few = pca_coefficients(prior, cells[:4], values[:4], eps=eps)
    assert few.shape == (3, 6) and np.all(few[:, 4:] == 0) and np.all(few[:, :4] != 0)
    position = valid_position(cells[:4])
    scaled = prior.components[:4, position].T.astype(np.float64) * np.sqrt(prior.variances[:4])
    target = prior.map_values(cells[:4], values[:4], eps) - prior.mean[position, None]
    x = np.linalg.solve(scaled.T @ scaled + 0.03 * np.eye(4), scaled.T @ target)
    np.testing.assert_allclose(few[:, :4], (x * np.sqrt(prior.variances[:4])[:, None]).T, rtol=1e-6)
    many = pca_coefficients(prior, cells, values, eps=eps)
    assert np.all(many != 0)
    # a larger ridge pulls the coefficients towards the database's mean
    pulled = pca_coefficients(prior, cells, values, ridge=100.0, eps=eps)
    assert np.linalg.norm(pulled / np.sqrt(prior.variances)) < np.linalg.norm(many / np.sqrt(prior.variances))


def test_prior_methods_need_a_prior_and_refuse_foreign_options(tables):
    valid, cells, values = sample_reference(tables["fabric"], 0.01)
    with pytest.raises(ValueError, match="needs a learned prior"):
        reconstruct(cells, values, method="prior")
    with pytest.raises(ValueError, match="unknown"):
        reconstruct(cells, values, method="nielsen")


def test_prior_never_loses_to_fast_where_readings_are_dense(prior, tables):
    reference = tables["fabric"]
    fast, _ = run_trial(reference, 0.05, method="fast")
    combined, _ = run_trial(reference, 0.05, method="prior", prior=prior)
    assert combined["render_psnr"] >= fast["render_psnr"] - 0.5


def test_prior_fills_the_cells_out_of_reach_from_what_it_knows(prior, tables):
    # The rig cannot reach grazing cells; a prior that knows the material fills them better than fast's
    # smooth extension does.
    reference = tables["glossy-plastic"]
    reach = RigModel.default().reachable_mask()
    _, fast = run_trial(reference, 0.05, method="fast", measurable=reach)
    _, combined = run_trial(reference, 0.05, method="prior", prior=prior, measurable=reach)
    out = geometric_valid_mask() & ~reach

    def error(table):
        truth = np.log(reference[out] + 1e-3)
        return float(np.sqrt(np.mean((np.log(table[out] + 1e-3) - truth) ** 2)))

    assert error(combined) < 0.8 * error(fast)
    assert render_psnr(reference, combined) > render_psnr(reference, fast)


def test_where_readings_are_dense_everywhere_the_combined_method_is_fast(prior, tables):
    # At 5 % of every cell hardly any valid cell lies beyond PriorSettings.near steps of a reading: the prior's
    # fit is not made.  Where the rig leaves a blind region it is, and fills it.
    from gonio.reconstruction.prior_fit import PriorSettings

    valid, cells, values = sample_reference(tables["rough-metal"], 0.05, seed=1)
    fast = reconstruct(cells, values, method="fast", valid=valid)
    np.testing.assert_array_equal(reconstruct(cells, values, method="prior", prior=prior, valid=valid), fast)
    always = reconstruct(cells, values, method="prior", prior=prior, valid=valid,
                         prior_settings=PriorSettings(min_blended_share=0.0))
    changed = np.any(always != fast, axis=-1)
    assert 0 < changed.sum() < 0.01 * valid.sum()
    reach = RigModel.default().reachable_mask()
    keep = reach.reshape(-1)[cells]
    fast = reconstruct(cells[keep], values[keep], method="fast", valid=valid)
    combined = reconstruct(cells[keep], values[keep], method="prior", prior=prior, valid=valid)
    assert np.any(combined[valid & ~reach] != fast[valid & ~reach])


def test_the_coarse_offset_spreads_residuals_as_the_full_grid_warm_start_does():
    from gonio.reconstruction.fast import warm_start
    from gonio.reconstruction.grid import GRID_SHAPE
    from gonio.reconstruction.prior_fit import smooth_offset

    rng = np.random.default_rng(3)
    valid = np.flatnonzero(geometric_valid_mask())
    cells = np.sort(rng.choice(valid, 20_000, replace=False))
    i, j, k = np.unravel_index(cells, GRID_SHAPE)
    # A smooth residual (what a prior's fit leaves at readings, in log units) with a wrapped phi_d term.
    smooth = np.stack([0.3 * np.sin(i / 15.0) + 0.2 * np.cos(2 * np.pi * k / 180), 0.01 * j - 0.4,
                       np.full(cells.size, 0.25)])
    targets = np.sort(rng.choice(valid, 50_000, replace=False))
    coarse = smooth_offset(cells, smooth, 3.0, targets)
    measured = np.zeros(GRID_SHAPE, dtype=bool)
    measured.reshape(-1)[cells] = True
    grid = np.zeros((3,) + GRID_SHAPE, dtype=np.float32)
    grid.reshape(3, -1)[:, cells] = smooth
    full = warm_start(measured, grid, 3.0).reshape(3, -1)[:, targets]
    np.testing.assert_allclose(coarse[2], 0.25, atol=1e-5)  # a constant residual is moved as it is
    assert np.max(np.abs(coarse - full)) < 0.05 and np.sqrt(np.mean((coarse - full) ** 2)) < 0.01


def test_map_values_refuses_cells_below_the_horizon(prior):
    below = np.flatnonzero(~geometric_valid_mask())[:3]
    assert np.all(valid_position(below) < 0)
    with pytest.raises(PriorError, match="below the horizon"):
        prior.map_values(below, np.ones((3, 3)), np.full(3, 1e-3))


# --------------------------------------------------------------------------- choosing the method


def test_default_method_is_prior_only_where_a_prior_is_available(prior_file):
    assert not default_prior_path().exists()  # conftest points the default prior at an empty folder
    assert choose_method() == ("fast", None)
    method, loaded = choose_method(None, str(prior_file))
    assert method == "prior" and loaded.trained_on == Prior.load(prior_file).trained_on
    with pytest.raises(PriorError, match="uses no prior"):
        choose_method("fast", str(prior_file))
    with pytest.raises(PriorError, match="no such file"):
        choose_method("prior", "/nonexistent/prior.npz")


# --------------------------------------------------------------------------- the commands


def test_gonio_prior_train_and_show_on_the_nielsen_fits(tmp_path):
    out = tmp_path / "nielsen.npz"
    result = _gonio("prior", "train", "--db", "nielsen", "--components", "8", "-o", out, "--json")
    summary = json.loads(result.stdout)
    assert summary["components"] == 8 and summary["materials"] == 8 and summary["path"] == str(out)
    shown = json.loads(_gonio("prior", "show", out, "--json").stdout)
    assert shown["trained_on"] == summary["trained_on"] and all(n.startswith("nielsen/") for n in shown["trained_on"])
    excluded = summary["trained_on"][0]
    result = _gonio("prior", "train", "--db", "nielsen", "--exclude", excluded, "--components", "4",
                    "-o", tmp_path / "less.npz", "--json")
    assert excluded not in json.loads(result.stdout)["trained_on"]


@pytest.mark.parametrize("args, message", [
    (["prior", "train", "--db", "nielsen"], "give -o PRIOR.npz"),
    (["prior", "train", "--db", "nielsen", "--exclude", "no-such-material", "-o", "x.npz"], "unknown material"),
    (["prior", "train", "--default", "--db", "rgl"], "leave out --db"),
    (["prior", "show", "/nonexistent.npz"], "no such file"),
    (["prior", "show", "default"], "not built yet"),
    (["trial", "--builtin", "fabric", "--rate", "0.01", "--method", "fast", "--prior", "x.npz"], "uses no prior"),
    (["trial", "--builtin", "fabric", "--rate", "0.01", "--prior", "/nonexistent.npz"], "no such file"),
])
def test_prior_usage_errors_are_one_line(args, message, tmp_path):
    result = _gonio(*args, check=False)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gonio: error:") and message in lines[0], result.stderr


def test_gonio_trial_defaults_to_prior_once_the_default_prior_exists(prior_file, tmp_path):
    folder = tmp_path / "priors"
    env = {"GONIO_PRIOR_DIR": str(folder)}
    args = ("trial", "--builtin", "fabric", "--rate", "0.01", "--rig", "default", "--json")
    assert json.loads(_gonio(*args, env=env).stdout)["method"] == "fast"
    folder.mkdir()
    shutil.copy(prior_file, folder / default_prior_path().name)
    record = json.loads(_gonio(*args, env=env).stdout)
    assert record["method"] == "prior" and record["measured_share"] < 1
    record = json.loads(_gonio("trial", "--builtin", "fabric", "--rate", "0.01", "--method", "pca", "--prior",
                               prior_file, "--json").stdout)
    assert record["method"] == "pca" and record["render_psnr"] > 30


def test_gonio_demo_makes_its_final_table_with_the_prior(prior_file, tmp_path):
    result = _gonio("demo", "--material", "fabric", "--rate", "0.01", "--prior", prior_file, "--out",
                    tmp_path / "demo", "--json")
    record = json.loads(result.stdout)
    assert record["method"] == "prior" and record["state"] == "completed"
    assert record["render_psnr"] > 35
    # the table's provenance record names the prior that filled it in
    prior = json.loads(open(record["provenance"], encoding="utf-8").read())["reconstruction"]["prior"]
    assert prior["materials"] == len(prior["trained_on"]) > 0 and prior["components"] > 0


def test_the_combined_method_says_where_it_blended_and_how_far_the_two_fills_disagreed(prior, tables):
    # The error estimate of a final table reads these details: at a blended cell the table lies the prior's
    # share of the disagreement away from fast's, in fast's log domain.
    from gonio.reconstruction.reconstruct import log_table

    valid, cells, values = sample_reference(tables["glossy-plastic"], 0.05, seed=2)
    reach = RigModel.default().reachable_mask()
    keep = reach.reshape(-1)[cells]
    cells, values = cells[keep], values[keep]
    details = {}
    combined = reconstruct(cells, values, method="prior", prior=prior, valid=valid, details=details)
    fast = reconstruct(cells, values, method="fast", valid=valid)
    blended, share, gap = details["blended"], details["share"], details["disagreement"]
    assert gap.shape == (3, blended.size) and blended.size == share.size > 0
    # the blind region is a rig's: the prior's share there was measured on a held-out band of readings
    top = details["top_share"]
    assert details["band_share"] is not None and 0 < top <= 1
    assert (gap >= 0).all() and (share > 0).all() and (share <= top + 1e-12).all() and share.max() == top
    assert valid.reshape(-1)[blended].all() and not np.isin(blended, cells).any()
    assert (~reach.reshape(-1)[blended]).mean() > 0.9  # the blind region, almost only
    _, _, eps = log_table(cells, values)
    moved = np.abs(np.log(combined.reshape(-1, 3)[blended] + eps) - np.log(fast.reshape(-1, 3)[blended] + eps))
    positive = (combined.reshape(-1, 3)[blended] > 0) & (fast.reshape(-1, 3)[blended] > 0)
    np.testing.assert_allclose(moved[positive], (share[:, None] * gap.T)[positive], atol=2e-3)
    dense = {}
    valid, cells, values = sample_reference(tables["rough-metal"], 0.05, seed=1)
    reconstruct(cells, values, method="prior", prior=prior, valid=valid, details=dense)
    assert dense["blended"].size == 0 and dense["disagreement"].shape == (3, 0)


def test_the_prior_share_is_measured_on_held_out_readings_and_fixed_without_them(prior, tables):
    # Next to a rig's blind region the share comes from a band of held-out readings: a prior that
    # knows the material (trained on it) earns a large share.  At a tiny budget the blind region is
    # everywhere, no band can be held out, and the fixed share holds.
    valid, cells, values = sample_reference(tables["glossy-plastic"], 0.05, seed=2)
    keep = RigModel.default().reachable_mask().reshape(-1)[cells]
    details = {}
    reconstruct(cells[keep], values[keep], method="prior", prior=prior, valid=valid, details=details)
    assert details["band_share"] > 0.7 and details["top_share"] == pytest.approx(
        min(1.0, 0.6 * (details["band_share"] - 0.1) / 0.9))
    valid, cells, values = sample_reference(tables["glossy-plastic"], 0.001, seed=2)
    details = {}
    reconstruct(cells, values, method="prior", prior=prior, valid=valid, details=details)
    assert details["band_share"] is None and details["top_share"] == 0.5 and details["share"].max() == 0.5


def test_with_a_few_dozen_readings_the_prior_takes_over_next_to_them(prior, tables):
    # 40 readings: the blind region is everywhere and fast's continuation of so few readings is poor, so the
    # prior's fit takes the whole share from one grid step out; the table is closer to the truth than with
    # the dense budgets' half and half beyond three steps.
    from gonio.reconstruction.prior_fit import PriorSettings

    reference = tables["glossy-plastic"]
    valid, cells, values = sample_reference(reference, 0.01, seed=4)
    cells, values = cells[::280][:40], values[::280][:40]
    details = {}
    sparse = reconstruct(cells, values, method="prior", prior=prior, valid=valid, details=details)
    assert details["band_share"] is None and details["top_share"] == 1.0 and details["share"].max() == 1.0
    assert np.isin(details["blended"], cells).sum() == 0 and details["blended"].size > 0.99 * valid.sum()
    dense_rule = PriorSettings(sparse_share=PriorSettings.share, sparse_near=PriorSettings.near,
                               sparse_ramp=PriorSettings.ramp)
    dense = reconstruct(cells, values, method="prior", prior=prior, valid=valid, prior_settings=dense_rule)
    assert render_psnr(reference, sparse) > render_psnr(reference, dense) + 1


def test_the_prior_share_is_measured_against_fasts_own_continuation_of_the_band(prior, tables):
    # Where fast fills the blind region from its converged coarse solve, that fill is what the prior has to
    # beat on the held-out band: a fill that predicts the band exactly leaves the prior no share, while a
    # fast that keeps its short continuation is judged by the smooth proxy as before.
    from gonio.reconstruction import prior_fit
    from gonio.reconstruction.fast import BlindFill, FastSettings, FillTest, nearest_samples
    from gonio.reconstruction.reconstruct import log_table

    valid, cells, values = sample_reference(tables["glossy-plastic"], 0.05, seed=2)
    keep = RigModel.default().reachable_mask().reshape(-1)[cells]
    cells, values = cells[keep], values[keep]
    measured, logs, eps = log_table(cells, values)
    distance, _ = nearest_samples(measured)
    settings = prior_fit.PriorSettings()
    ramp = np.clip((distance.reshape(-1)[geometric_valid_mask().reshape(-1)] - settings.near) / settings.ramp, 0, 1)

    band_fit = prior_fit._band_prior(prior, cells, values, None, settings, eps, logs, distance, ramp,
                                     FastSettings().warm_start_sigma)

    def share(fill):
        return prior_fit._band_share(band_fit, logs, fill)

    proxy = share(None)
    assert proxy > 0.7  # the prior knows the material: it predicts the band better than a smooth continuation
    held = np.unique(cells)
    observed = logs.reshape(3, -1)[:, held]
    exact = FillTest(held, observed, short=observed + 1.0, converged=observed.copy())
    assert share(BlindFill(True, exact)) == 0.0
    assert share(BlindFill(False, exact)) == proxy  # fast keeps its short continuation: the proxy judges
    partial = FillTest(held[::2], observed[:, ::2], short=observed[:, ::2], converged=observed[:, ::2])
    assert share(BlindFill(True, partial)) == proxy  # a test that did not hold out the same band says nothing
