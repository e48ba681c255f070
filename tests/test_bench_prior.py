"""gonio bench prior: the held-out study on a real local dask cluster, its report and its options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gonio.bench import common, prior_report, prior_study, prior_tasks
from gonio.bench.prior_tasks import TableLoader
from gonio.reconstruction.materials import builtin_table
from gonio.reconstruction.prior import Prior, train_prior

from cli_support import assert_one_line_error, run_gonio

BUILTINS = [("builtin", "glossy-plastic"), ("builtin", "rough-metal"), ("builtin", "fabric")]


def test_budgets_are_read_and_refused_clearly():
    assert prior_study.parse_budget("0.01") == ("0.01", "rate", 0.01)
    assert prior_study.parse_budget("5%") == ("0.05", "rate", 0.05)
    assert prior_study.parse_budget("r20") == ("r20", "random", 20)
    assert prior_study.parse_budget("100") == ("100", "optimal", 100)
    for bad in ("0", "r0", "1.5", "-0.1", "nan", "r", "x20", "10%%"):
        with pytest.raises(prior_study.StudyError, match="budget"):
            prior_study.parse_budget(bad)


def test_the_folds_are_a_fixed_partition_with_nothing_special_about_the_seeds():
    names = [f"material-{i:03d}" for i in range(94)] + list(common.SEED_MATERIALS)
    folds = prior_study.split_folds(names, 5)
    assert folds == prior_study.split_folds(list(reversed(names)), 5)  # the order given does not matter
    assert sorted(n for fold in folds for n in fold) == sorted(names)
    assert [len(f) for f in folds] == [20] * 5
    with pytest.raises(prior_study.StudyError, match="folds"):
        prior_study.split_folds(names, 1)


def test_a_tiny_sweep_on_two_workers_records_every_trial_and_resumes(tmp_path, merl_dir):
    pool = BUILTINS + [("merl", "dark-red-paint")]
    kwargs = dict(folds=2, budgets=["r20"], methods=["fast", "pca", "prior"], reaches=["all"],
                  components=3, fold_materials=1, out=tmp_path / "out", pool=pool, test={},
                  loader=TableLoader({"merl": merl_dir}), prior_cache=tmp_path / "priors", workers=2)
    data = prior_study.run(**kwargs)
    split = data["config"]["split"]
    scored = [fold[0] for fold in split]
    expected = {(str(f), name, "r20", "all", method, 0) for f, name in enumerate(scored)
                for method in ("fast", "pca", "prior")}
    got = [(str(t["fold"]), t["material"], t["budget"], t["reach"], t["method"], t["seed"]) for t in data["trials"]]
    assert sorted(got) == sorted(expected) and not data["failures"]
    assert data["runs"][-1]["trials_run"] == data["runs"][-1]["trials_planned"] == 6
    assert data["runs"][-1]["priors_trained"] == 2
    assert {t["samples"] for t in data["trials"]} == {20}
    assert all((t["prior"] is None) == (t["method"] == "fast") for t in data["trials"])
    for t in data["trials"]:  # every prior held its fold's materials out
        assert np.isfinite(t["render_psnr"]) and t["render_psnr"] > 10
        if t["prior"] is None:
            continue
        prior = Prior.load(tmp_path / "priors" / f"{t['prior']}.npz")
        fold = split[int(t["fold"])]
        assert len(prior.trained_on) == len(pool) - len(fold)
        assert not {n.split("/")[1] for n in prior.trained_on} & set(fold)

    files = common.ResultFiles(tmp_path / "out", prior_study.NAME)
    assert len(json.loads(files.json.read_text())["trials"]) == 6
    markdown = files.md.read_text()
    assert "## Targets" in markdown and "## Metric 1 (dB): merl folds" in markdown
    assert "INCOMPLETE" in markdown  # four materials are not the 100 of MERL

    again = prior_study.run(**kwargs, resume=True)
    assert again["runs"][-1]["trials_run"] == 0 and again["runs"][-1]["priors_trained"] == 0
    assert len(again["runs"]) == 2 and len(again["trials"]) == 6

    # A wider sweep resumed runs only what is new, with the priors already trained, here on a cluster of its
    # own given by its scheduler's address (which the study leaves running).
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        wider = prior_study.run(**dict(kwargs, budgets=["r20", "0.01"], methods=["pca"], workers=None,
                                       scheduler=cluster.scheduler_address), resume=True)
        assert len(cluster.workers) == 1
    assert wider["runs"][-1]["cluster"].startswith("tcp://")
    assert wider["runs"][-1]["trials_run"] == 2 and wider["runs"][-1]["priors_trained"] == 0
    assert sorted(t["budget"] for t in wider["trials"]) == ["0.01", "0.01", "r20", "r20"]
    assert len(wider["set_aside"]) == 4  # fast and prior, kept for a run that asks for them again


@pytest.fixture(scope="module")
def small_prior(tmp_path_factory):
    names = ["glossy-plastic", "rough-metal"]
    prior = train_prior((builtin_table(n) for n in names), [f"builtin/{n}" for n in names], components=2)
    return prior.save(tmp_path_factory.mktemp("prior") / "prior.npz")


def _spec(**fields):
    spec = {"fold": 0, "db": "builtin", "material": "fabric", "budget": "r20", "kind": "random", "value": 20,
            "reach": "reachable", "method": "pca", "seed": 0, "prior": "h"}
    spec.update(fields)
    return spec


def test_reachable_trials_measure_only_what_the_rig_reaches(small_prior):
    reach = prior_tasks.reachable_mask()
    loader = TableLoader({})
    record = prior_tasks.trial_task(_spec(), loader, prior_path=str(small_prior))
    assert record["samples"] == 20 and record["method"] == "pca" and record["reach"] == "reachable"
    valid = builtin_table("fabric")[..., 0] >= 0
    cells = prior_tasks._random_cells(valid, 20, 0, reach)
    assert reach.ravel()[cells].all() and np.unique(cells).size == 20
    # a rate draws over every valid cell and keeps the reachable ones
    record = prior_tasks.trial_task(_spec(budget="0.001", kind="rate", value=0.001), loader,
                                    prior_path=str(small_prior))
    assert 0.5 < record["measured_share"] < 1
    assert record["samples"] == pytest.approx(record["measured_share"] * 0.001 * valid.sum(), abs=1)


def test_an_optimal_budget_measures_the_design_of_its_folds_prior(small_prior):
    cells = prior_tasks.optimal_task(str(small_prior), 20, "reachable")
    assert cells.size == 20 and np.unique(cells).size == 20
    assert prior_tasks.reachable_mask().ravel()[cells].all()


# --------------------------------------------------------------------------- the report


def _trial(material, budget, reach, method, psnr, fold=0, db="merl", seconds=1.0):
    return {"fold": fold, "db": db, "material": material, "budget": budget, "reach": reach, "method": method,
            "seed": 0, "prior": "h", "render_psnr": psnr, "seconds": seconds, "samples": 100}


def _data(trials, pool, test=None):
    config = {"folds": 5, "split": [], "pool": [["merl", n] for n in pool], "test": test or {},
              "budgets": ["20", "r20", "0.001", "0.01", "0.05"], "methods": ["fast", "pca", "prior"],
              "reaches": ["all", "reachable"], "components": 8, "seeds": 1}
    header = common.machine_header("gonio bench prior")
    return {"runs": [header], "config": config, "trials": trials, "failures": []}


def _good_trials(pool):
    trials = []
    for m in pool:
        trials += [_trial(m, "0.001", "all", "fast", 42.0), _trial(m, "0.001", "all", "prior", 46.0),
                   _trial(m, "20", "all", "pca", 30.0), _trial(m, "20", "all", "prior", 31.0),
                   _trial(m, "r20", "all", "pca", 25.0)]
        for budget in ("0.01", "0.05"):
            trials += [_trial(m, budget, reach, method, psnr, seconds=seconds)
                       for reach in ("all", "reachable")
                       for method, psnr, seconds in (("fast", 55.0, 2.0), ("prior", 55.2, 1.5))]
    return trials


def test_every_target_passes_on_complete_good_figures():
    pool = list(common.SEED_MATERIALS) + ["alum-bronze", "nickel"]
    data = _data(_good_trials(pool), pool)
    targets = prior_report.check_targets(data)
    assert [t["id"] for t in targets] == ["a", "b", "c", "d", "e"]
    assert [prior_report.status(t) for t in targets] == ["PASS"] * 5, targets
    markdown = prior_report.render_markdown(data)
    assert "(a) **PASS**" in markdown and "dark-red-paint" in markdown


def test_each_target_fails_when_missed_and_is_incomplete_when_partly_measured():
    pool = list(common.SEED_MATERIALS) + ["alum-bronze"]
    trials = _good_trials(pool)
    for t in trials:
        if (t["material"], t["budget"], t["reach"], t["method"]) == ("chrome-steel", "0.05", "reachable", "prior"):
            t["render_psnr"] = 50.0  # (a): 5 dB below all-cells fast; (d): prior 0.5+ dB below fast
        if t["budget"] == "20" and t["method"] == "prior":
            t["render_psnr"] = 29.0  # (c): below pca
        if t["budget"] == "0.001" and t["method"] == "prior" and t["material"] == "gold-paint":
            t["render_psnr"] = 44.0  # (b): under 45 dB on a seed
        if t["budget"] == "0.05" and t["method"] == "prior":
            t["seconds"] = 3.0  # (e): slower than fast
    targets = {t["id"]: prior_report.status(t) for t in prior_report.check_targets(_data(trials, pool))}
    assert targets == {"a": "FAIL", "b": "FAIL", "c": "FAIL", "d": "FAIL", "e": "FAIL"}

    partial = [t for t in _good_trials(pool) if t["material"] != "alum-bronze"]
    targets = {t["id"]: prior_report.status(t) for t in prior_report.check_targets(_data(partial, pool))}
    assert targets["b"] == "INCOMPLETE (so far PASS)" and targets["a"] == "PASS"
    targets = {t["id"]: prior_report.status(t) for t in prior_report.check_targets(_data([], pool))}
    assert set(targets.values()) == {"INCOMPLETE (not measured)"}


def test_the_test_databases_count_in_the_worst_case_and_get_their_own_table():
    pool = ["alum-bronze", "nickel"]
    trials = _good_trials(pool) + [_trial("rgl-paint", "0.01", "all", "fast", 50.0, fold="all", db="rgl"),
                                   _trial("rgl-paint", "0.01", "all", "prior", 48.0, fold="all", db="rgl")]
    data = _data(trials, pool, test={"rgl": ["rgl-paint"]})
    d = next(t for t in prior_report.check_targets(data) if t["id"] == "d")
    assert d["passed"] is False and "rgl rgl-paint" in d["detail"]
    assert "## Metric 1 (dB): rgl" in prior_report.render_markdown(data)


# --------------------------------------------------------------------------- the command


@pytest.mark.parametrize("args, words", [
    (["--methods", "fast,magic"], ["method 'magic' is unknown", "fast, pca, prior"]),
    (["--budgets", "0"], ["budget '0'", "rN for N random cells"]),
    (["--folds", "1"], ["--folds 1", "2..100"]),
    (["--reach", "everywhere"], ["reach 'everywhere' is unknown", "all, reachable"]),
])
def test_bad_options_are_one_line_errors(tmp_path, args, words):
    assert_one_line_error(run_gonio("bench", "prior", *args, "--out", str(tmp_path)), *words)


def test_the_command_resumes_a_finished_sweep_without_starting_a_cluster(tmp_path, monkeypatch, capsys):
    from gonio import cli

    try:
        pool = [("merl", n) for n in common.list_materials("merl")]
    except common.BenchError as error:
        pytest.skip(f"the MERL materials cannot be listed here: {error}")
    budget = prior_study.parse_budget("0.01")
    spec = prior_study.plan(pool=pool, test={}, folds=4, budgets=[budget], methods=["fast"], reaches=["all"],
                            components=8, seeds=1, tested={"dark-red-paint"})["specs"][0]
    record = dict(_trial("dark-red-paint", "0.01", "all", "fast", 50.0, fold=spec["fold"]), prior=spec["prior"])
    files = common.ResultFiles(tmp_path, prior_study.NAME)
    files.write({"runs": [], "trials": [record]}, "")
    monkeypatch.setattr(prior_study, "_client", None)  # a cluster would fail the test: nothing is left to run
    assert cli.main(["bench", "prior", "--folds", "4", "--materials", "dark-red-paint", "--test-db", "--methods",
                     "fast", "--budgets", "0.01", "--reach", "all", "--components", "8", "--out", str(tmp_path),
                     "--resume"]) in (0, None)
    out = capsys.readouterr().out
    assert [line[:3] for line in out.splitlines()[:5]] == ["(a)", "(b)", "(c)", "(d)", "(e)"]
    assert "(d) INCOMPLETE (not measured)" in out and f"wrote {tmp_path / 'prior.md'}" in out
    data = json.loads(files.json.read_text())
    assert data["runs"][-1]["trials_run"] == 0 and len(data["trials"]) == 1


def test_the_solver_threads_follow_gonio_threads(monkeypatch):
    from gonio.reconstruction import parallel

    monkeypatch.setenv(parallel.THREADS_VAR, "1")
    assert parallel.workers() == 1
    monkeypatch.setenv(parallel.THREADS_VAR, "not a number")
    assert parallel.workers() == max(1, min(len(__import__("os").sched_getaffinity(0)), 8))
