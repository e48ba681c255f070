"""``gonio bench sim-quality``: the whole pipeline on measured and built-in materials, scored against the truth.

Where ``paper-table`` samples a table directly, this runs what a user runs:
``gonio demo --material TABLE`` for each material (a simulator process
with its default noise, a 5 % plan on the reference rig with the default
exposure policy, acquisition over the serial protocol into a SQLite store,
online reconstruction; the final table by method ``prior`` with the default
prior, which the bench builds first if it is not yet), in a fresh process
each, and scores the final table against the clean one.  The rig cannot reach every cell (grazing angles
beyond its elevation limits, arms too close), so these figures sit below the
paper table's: they are what a lab gets, not what the solver can do.

Beside each row: a noise-free ``fast`` trial on the same rate's draw, from
every sampled cell and from the reachable ones only (the ceiling for this
rig without prior knowledge), the same reachable-only trial by ``prior``,
and the run's own estimate of its final table's render PSNR.  Then four studies: the same demo with the lamp
drifting (``gonio sim --drift``), the exposure policies on a tuning
material (Metric 1 against rig hours), the six seeds at larger exposure
budgets (how much of the gap to the noise-free ceiling is the photons the
budget buys, :func:`budget_trial`), and the README's ``gonio demo`` timed
in fresh processes.  The targets and the report are in
:mod:`gonio.bench.sim_quality_report`.

Results go to ``sim_quality.json`` / ``sim_quality.md``; ``resume`` keeps
what is recorded already::

    gonio bench sim-quality                 # every part (about 20 minutes here)
    gonio bench sim-quality --resume        # only what is missing
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

from ..self_command import gonio_command
from . import common
from .sim_quality_report import check_all, render_markdown

NAME = "sim_quality"
DEFAULT_RATE = 0.05
#: The built-in materials of ``gonio demo`` (rows after the seed's six).
BUILT_IN_MATERIALS = ("glossy-plastic", "rough-metal", "fabric")
DEFAULT_MATERIALS = (*common.SEED_MATERIALS, *BUILT_IN_MATERIALS)
#: Fresh ``gonio demo`` runs timed on the built-in material.
DEFAULT_DEMO_RUNS = 3
#: Lamp drift of the drift study (fraction per hour of the simulator's clock), and its materials.
DRIFT = 0.05
DRIFT_MATERIALS = ("dark-red-paint", "glossy-plastic")
#: The exposure-policy study runs on a material no target scores (it chose the default policy).
TRADEOFF_MATERIAL = "maroon-plastic"
#: ``(label, gonio demo / gonio plan options)`` of the exposure-policy study; the first is the baseline.
POLICIES = (
    ("fixed 10 ms", ("--exposure", "10")),
    ("auto, budget 1.0x", ("--exposure", "auto", "--exposure-budget", "1.0")),
    ("auto (default)", ()),
    ("auto, budget 1.5x", ("--exposure", "auto", "--exposure-budget", "1.5")),
    ("auto, budget 3x", ("--exposure", "auto", "--exposure-budget", "3")),
    ("auto, target 0.25", ("--exposure", "auto", "--exposure-target", "0.25")),
)

#: The budget study: each seed through the readings a demo of each exposure budget would store (``gonio trial
#: --sensor default --exposure auto --exposure-budget B``, which reads the plan as the run reads it); the
#: budgets are ratios of the fixed 10 ms plan's rig time, the first the default (target (b)'s bound).
BUDGETS = (1.15, 1.5, 2.0, 3.0)
BUDGET_MATERIALS = common.SEED_MATERIALS
#: What a budget trial's JSON record keeps.
_TRIAL_KEEP = ("render_psnr", "rig_hours", "exposures", "samples", "seconds", "method", "median_sigma")

#: What a demo's JSON record keeps.
_KEEP = ("material", "render_psnr", "paper_psnr", "log_rmse", "readings", "planned", "seconds",
         "acquisition_seconds", "readings_per_s", "final_reconstruction_seconds", "saturation_retries",
         "timings", "estimated_render_psnr", "estimate", "rig_seconds", "exposures", "estimated_seconds", "method")


def demo_run(material, rate, seed=0, options=(), workdir=None) -> dict:
    """One ``gonio demo --json`` on ``material`` (a table path or a built-in name; None: the default)."""
    with tempfile.TemporaryDirectory(dir=workdir) as out:
        chosen = [] if material is None else ["--material", str(material)]
        record = _json_record(gonio_command("demo", *chosen, "--rate", rate, "--seed", seed, *options, "--out", out,
                                            "--json"), f"gonio demo on {material} {' '.join(map(str, options))}")
    return {key: record.get(key) for key in _KEEP}


def _json_record(command, what) -> dict:
    """The last stdout line of ``command`` as JSON; a BenchError naming ``what`` and its output's tail if it fails."""
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        raise common.BenchError(f"{what} failed (status {done.returncode}): " + " | ".join(tail))
    return json.loads(done.stdout.strip().splitlines()[-1])


def budget_trial(material, rate, budget, seed=0) -> dict:
    """One ``gonio trial`` of ``material`` with the sensor model at auto exposure within ``budget``, ``--json``.

    The readings are what ``gonio demo --material MATERIAL --exposure-budget BUDGET`` stores (the same plan,
    exposure policy, lamp references and simulator noise, run in-process:
    :mod:`gonio.acquisition.offline_run`), reconstructed by the default method: a demo's Metric 1 at a
    tenth of its wall time (dark-red-paint at the default budget: 56.87 dB here, 56.93 by ``gonio demo``).
    """
    command = gonio_command("trial", str(material), "--rate", rate, "--seed", seed, "--sensor", "default",
                            "--exposure", "auto", "--exposure-budget", budget, "--json")
    record = _json_record(command, f"gonio trial on {material} at budget {budget:g}")
    return {key: record.get(key) for key in _TRIAL_KEEP}


def plan_seconds(rate, options=(), seed=0) -> float:
    """The estimated rig time of ``gonio plan --rate RATE OPTIONS`` (what the plan file says), seconds."""
    with tempfile.TemporaryDirectory() as out:
        command = gonio_command("plan", "--rate", rate, "--seed", seed, *options,
                                "-o", str(Path(out) / "plan.json"), "--json")
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            raise common.BenchError(f"gonio plan {' '.join(options)} failed: {done.stderr.strip()[-300:]}")
        return float(json.loads(done.stdout)["estimated_seconds"])


def reachable_only(material, rate, seed=0) -> dict:
    """Metric 1 of a noise-free ``fast`` trial on all sampled cells and on the rig-reachable ones only.

    Separates what the rig's reach costs from what the noise and the
    acquisition cost: the same draw as ``gonio trial``, reconstructed once
    from every sampled cell and once without the cells the reference rig
    cannot reach.
    """
    from ..devices.rig_model import RigModel
    from ..reconstruction.materials import load_material
    from ..reconstruction.metrics import render_psnr
    from ..reconstruction.prior_store import default_prior
    from ..reconstruction.reconstruct import reconstruct
    from ..reconstruction.trial import sample_reference

    reference = load_material(str(material))
    valid, cells, values = sample_reference(reference, rate, seed=seed)
    reach = RigModel.default().reachable_mask()
    keep = reach.ravel()[cells]
    prior_table = reconstruct(cells[keep], values[keep], valid=valid, method="prior", prior=default_prior(),
                              reach=reach)
    return {"all_cells_psnr": render_psnr(reference, reconstruct(cells, values, valid=valid)),
            "reachable_only_psnr": render_psnr(reference, reconstruct(cells[keep], values[keep], valid=valid)),
            "prior_reachable_only_psnr": render_psnr(reference, prior_table),
            "reachable_share": float(keep.mean())}


def _build_default_prior():
    from ..reconstruction.prior_store import default_prior

    default_prior(announce=common.log)


def _source(name, merl_dir):
    """What ``gonio demo --material`` gets for ``name``: a built-in's name, else its table's path."""
    return name if name in BUILT_IN_MATERIALS else common.table_path(name, merl_dir)


def run(*, merl_dir, rate=DEFAULT_RATE, materials=DEFAULT_MATERIALS, out=common.DEFAULT_OUT,
        command="gonio bench sim-quality", resume=False, runner=demo_run,
        reach=reachable_only, planner=plan_seconds, demo_runs=DEFAULT_DEMO_RUNS, drift_materials=DRIFT_MATERIALS,
        tradeoff_material=TRADEOFF_MATERIAL, policies=POLICIES, budgets=BUDGETS, budget_materials=BUDGET_MATERIALS,
        trialer=budget_trial, prepare=None) -> dict:
    """Every part of the bench (module docstring) in order; returns the data written.

    ``prepare`` is called first (default: build the default prior if it is
    absent, so that every demo makes its final table with it).
    """
    (prepare or _build_default_prior)()
    materials = list(materials)
    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, rate=rate)
    data = {"bench": "sim-quality", "runs": [header],
            "config": {"rate": rate, "materials": materials, "demo_runs": int(demo_runs), "drift": DRIFT,
                       "drift_materials": list(drift_materials), "tradeoff_material": tradeoff_material,
                       "policies": [label for label, _ in policies], "budgets": [float(b) for b in budgets],
                       "budget_materials": list(budget_materials)},
            "results": [], "drift": [], "policies": [], "budgets": [], "demo_timing": []}
    if resume and (old := files.load()) is not None:
        data["runs"] = list(old.get("runs", [])) + [header]
        for part, key, wanted in (("results", "material", materials), ("drift", "material", drift_materials),
                                  ("policies", "policy", data["config"]["policies"])):
            data[part] = [r for r in old.get(part, []) if r.get(key) in wanted and r.get("rate") == rate]
        data["budgets"] = [r for r in old.get("budgets", []) if r.get("rate") == rate
                           and r.get("material") in budget_materials and r.get("budget") in data["config"]["budgets"]]
        data["demo_timing"] = [r for r in old.get("demo_timing", []) if r.get("rate") == rate][:demo_runs]

    def save():
        files.write(data, render_markdown(data))

    def missing(part, key, names):
        done = {r[key] for r in data[part]}
        return [name for name in names if name not in done]

    save()
    todo = missing("results", "material", materials)
    with common.progress_bar(total=len(materials), initial=len(materials) - len(todo), desc="sim-quality",
                             unit="run") as bar:
        for name in todo:
            source = _source(name, merl_dir)
            record = dict(runner(source, rate), **reach(source, rate), material=name, rate=rate)
            data["results"].append(common.restore_trial(record))
            common.log(f"{name}: metric 1 {common.fmt(record['render_psnr'])} dB (estimated "
                       f"{common.fmt(record.get('estimated_render_psnr'))}) from {record['readings']:,} readings")
            save()
            bar.update()
    for name in missing("drift", "material", drift_materials):
        record = runner(_source(name, merl_dir), rate, options=("--drift", DRIFT))
        data["drift"].append(common.restore_trial(dict(record, material=name, rate=rate, drift=DRIFT)))
        common.log(f"{name} with lamp drift {DRIFT:g}/h: metric 1 {common.fmt(record['render_psnr'])} dB")
        save()
    options_of = dict(policies)
    for label in missing("policies", "policy", [label for label, _ in policies]):
        options = options_of[label]
        record = runner(_source(tradeoff_material, merl_dir), rate, options=options)
        data["policies"].append(common.restore_trial(dict(
            record, policy=label, options=list(options), material=tradeoff_material, rate=rate,
            plan_seconds=planner(rate, options))))
        common.log(f"{label}: metric 1 {common.fmt(record['render_psnr'])} dB")
        save()
    done = {(r["material"], r["budget"]) for r in data["budgets"]}
    for name in budget_materials:
        for budget in data["config"]["budgets"]:
            if (name, budget) in done:
                continue
            record = trialer(_source(name, merl_dir), rate, budget)
            data["budgets"].append(common.restore_trial(dict(record, material=name, budget=budget, rate=rate)))
            common.log(f"{name} at exposure budget {budget:g}x: metric 1 {common.fmt(record['render_psnr'])} dB")
            save()
    # The README's own command, timed in fresh processes one after another (nothing else of the bench runs).
    while len(data["demo_timing"]) < demo_runs:
        record = dict(runner(None, rate), rate=rate)
        data["demo_timing"].append(common.restore_trial(record))
        common.log(f"gonio demo ({record.get('material')}): {record['seconds']:.1f} s")
        save()
    data["targets"] = check_all(data)
    save()
    return data
