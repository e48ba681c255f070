"""``gonio plan --count N --strategy optimal --prior P``: the plan file it writes and the arguments it refuses."""

from __future__ import annotations

import pytest

from gonio.acquisition.plan import Plan
from gonio.acquisition.plan_file import PlanError
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.optimal import optimal_cells
from gonio.reconstruction.prior import Prior

from cli_support import assert_one_line_error, run_gonio
from prior_support import small_prior


@pytest.fixture(scope="module")
def prior_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("prior") / "small.npz"
    small_prior().save(path)
    return path


@pytest.fixture(scope="module")
def optimal_20(tmp_path_factory, prior_file):
    """``gonio plan --count 20 --strategy optimal`` run once: (its CompletedProcess, the plan file it wrote).

    Shared by the test of that plan and the test of the plan file's strategy fields (which needs any
    optimal plan's file; it used to make a plan of 5 cells of its own, 12 s of the suite).
    """
    out = tmp_path_factory.mktemp("optimal") / "plan.json"
    result = run_gonio("plan", "--count", "20", "--strategy", "optimal", "--prior", prior_file, "--seed", "4",
                       "-o", out)
    return result, out


def test_optimal_plan_of_20_cells(optimal_20, prior_file):
    result, out = optimal_20
    assert result.returncode == 0, result.stderr
    assert "20 optimal cells" in result.stdout and "small.npz" in result.stdout
    plan = Plan.load(out)
    # The design only takes cells the rig reaches, so each one gets a pose: all 20 are planned.
    assert plan.counts["sampled"] == 20 and plan.counts["planned"] == len(plan) == 20
    assert plan.counts["unreachable"] == 0
    assert plan.strategy == "optimal"
    assert plan.prior == {"name": "small.npz", "trained_on": 3, "components": 4, "mapping": "log",
                          "criterion": "iopt"}
    expected = optimal_cells(Prior.load(prior_file), 20, RigModel.default().reachable_mask(), seed=4)
    assert sorted(plan.cells.tolist()) == sorted(expected.tolist())
    assert plan.ordering == "nearest-neighbour"
    again = Plan.from_dict(plan.to_dict())  # the file's new fields read back
    assert again.strategy == "optimal" and again.prior == plan.prior


def test_optimal_plan_takes_the_default_prior_without_prior(tmp_path, prior_file, monkeypatch):
    import shutil

    from gonio.reconstruction.prior_store import default_prior_path

    monkeypatch.setenv("GONIO_PRIOR_DIR", str(tmp_path / "priors"))
    default = default_prior_path()
    default.parent.mkdir()
    shutil.copy(prior_file, default)
    out = tmp_path / "plan.json"
    result = run_gonio("plan", "--count", "20", "--strategy", "optimal", "--seed", "4", "-o", out)
    assert result.returncode == 0, result.stderr
    plan = Plan.load(out)
    assert plan.prior == {"name": "default", "trained_on": 3, "components": 4, "mapping": "log",
                          "criterion": "iopt"}
    assert len(plan) == 20


def test_optimal_plan_records_its_criterion_and_older_plans_read_as_iopt(tmp_path, prior_file):
    out = tmp_path / "plan.json"
    result = run_gonio("plan", "--count", "12", "--strategy", "optimal", "--prior", prior_file, "--seed", "1",
                       "--criterion", "dopt", "-o", out)
    assert result.returncode == 0, result.stderr
    assert "criterion dopt" in result.stdout
    plan = Plan.load(out)
    assert plan.prior["criterion"] == "dopt"
    expected = optimal_cells(Prior.load(prior_file), 12, RigModel.default().reachable_mask(), seed=1,
                             criterion="dopt")
    assert sorted(plan.cells.tolist()) == sorted(expected.tolist())
    data = plan.to_dict()
    older = {**data, "prior": {k: v for k, v in data["prior"].items() if k != "criterion"}}
    assert Plan.from_dict(older).prior["criterion"] == "iopt"   # a plan made before the field


def test_random_plan_of_a_count(tmp_path):
    out = tmp_path / "plan.json"
    result = run_gonio("plan", "--count", "50", "--seed", "2", "-o", out, "--json")
    assert result.returncode == 0, result.stderr
    plan = Plan.load(out)
    assert plan.counts["sampled"] == 50 and plan.strategy is None and "strategy" not in plan.to_dict()
    assert plan.counts["planned"] + plan.counts["unreachable"] == 50


def test_plan_file_strategy_fields_are_checked(optimal_20):
    result, out = optimal_20
    assert result.returncode == 0, result.stderr
    data = Plan.load(out).to_dict()
    assert data["strategy"] == "optimal" and data["prior"]["criterion"] == "iopt"
    for change, field in [({"strategy": "best"}, "strategy"), ({"prior": None}, "prior"),
                          ({"prior": {"name": "x"}}, "prior.trained_on"),
                          ({"prior": {**data["prior"], "criterion": "best"}}, "prior.criterion")]:
        with pytest.raises(PlanError, match=f"'{field}'"):
            Plan.from_dict({**data, **change})
    no_strategy = {k: v for k, v in data.items() if k != "strategy"}
    with pytest.raises(PlanError, match="'prior'"):
        Plan.from_dict(no_strategy)


@pytest.mark.parametrize("args,words", [
    (["--count", "0", "--strategy", "optimal"], ["--count"]),
    (["--count", "5000", "--strategy", "optimal", "--prior", "@"], ["count 5000", "1..2,000"]),
    (["--rate", "0.01", "--strategy", "optimal", "--prior", "@"], ["--count"]),
    (["--count", "20", "--prior", "@"], ["--prior is for --strategy optimal"]),
    (["--count", "20", "--rate", "0.01"], ["--rate", "--count"]),
    (["--count", "2000000"], ["count 2000000"]),
    (["--count", "20", "--strategy", "best"], ["--strategy"]),
    (["--count", "20", "--criterion", "dopt"], ["--criterion is for --strategy optimal"]),
    (["--count", "20", "--strategy", "optimal", "--prior", "@", "--criterion", "aopt"], ["--criterion"]),
])
def test_optimal_plan_bad_arguments(tmp_path, prior_file, args, words):
    args = [str(prior_file) if a == "@" else a for a in args]
    result = run_gonio("plan", *args, "-o", tmp_path / "p.json", timeout=120)
    assert_one_line_error(result, *words)
    assert not (tmp_path / "p.json").exists()


def test_truncated_or_missing_prior_file(tmp_path, prior_file):
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(prior_file.read_bytes()[:100_000])
    for path, words in [(truncated, ["truncated.npz", "not a gonio prior file"]),
                        (tmp_path / "none.npz", ["none.npz", "no such file"])]:
        result = run_gonio("plan", "--count", "20", "--strategy", "optimal", "--prior", path,
                           "-o", tmp_path / "p.json", timeout=120)
        assert_one_line_error(result, *words)
    assert not (tmp_path / "p.json").exists()
