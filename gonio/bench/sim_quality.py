"""``gonio bench sim-quality``: the whole pipeline on the six seed materials, scored against the truth.

Where ``paper-table`` samples a table directly, this runs what a user runs:
``gonio demo --material TABLE`` for each seed material (a simulator process
with its default noise, a 5 % plan on the reference rig, acquisition over
the serial protocol into a SQLite store, online reconstruction), in a fresh
process each, and scores the final table against the clean one.  The rig
cannot reach every cell (grazing angles beyond its elevation limits, arms
too close), so these figures sit below the paper table's: they are what a
lab gets, not what the solver can do.

Targets (the service issue): render PSNR (Metric 1) of dark-red-paint at
5 % of at least 40 dB; and ``gonio demo`` as the README runs it (the
built-in material, no options) finishing in under a minute, every one of
``demo_runs`` fresh runs (the median is reported beside the worst).

Results go to ``sim_quality.json`` / ``sim_quality.md``; ``resume`` keeps
the materials already recorded.
"""

from __future__ import annotations

import json
import subprocess
import tempfile

from ..reconstruction.sampling import percent
from ..self_command import gonio_command
from . import common
from .common import fmt, markdown_table

NAME = "sim_quality"
TARGET_MATERIAL = "dark-red-paint"
TARGET_DB = 40.0
DEFAULT_RATE = 0.05
#: Fresh ``gonio demo`` runs timed on the built-in material.
DEFAULT_DEMO_RUNS = 3
TARGET_DEMO_SECONDS = 60.0


def demo_run(table, rate, seed=0, workdir=None) -> dict:
    """One ``gonio demo --json`` on ``table`` (None: the built-in default) in a fresh process; its record."""
    with tempfile.TemporaryDirectory(dir=workdir) as out:
        material = [] if table is None else ["--material", str(table)]
        command = gonio_command("demo", *material, "--rate", rate, "--seed", seed, "--out", out, "--json")
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
            raise common.BenchError(f"gonio demo on {table} failed (status {done.returncode}): "
                                    + " | ".join(tail))
        record = json.loads(done.stdout.strip().splitlines()[-1])
    keep = ("material", "render_psnr", "paper_psnr", "log_rmse", "readings", "planned", "seconds",
            "acquisition_seconds", "readings_per_s", "final_reconstruction_seconds", "saturation_retries",
            "timings")
    return {key: record.get(key) for key in keep}


def reachable_only(table, rate, seed=0) -> dict:
    """Metric 1 of a noise-free ``fast`` trial on all sampled cells and on the rig-reachable ones only.

    Separates what the rig's reach costs from what the noise and the
    acquisition cost: the same draw as ``gonio trial``, reconstructed once
    from every sampled cell and once without the cells the reference rig
    cannot reach.
    """
    from ..devices.rig_model import RigModel
    from ..reconstruction.merl import read_merl
    from ..reconstruction.metrics import render_psnr
    from ..reconstruction.reconstruct import reconstruct
    from ..reconstruction.trial import sample_reference

    reference = read_merl(table)
    valid, cells, values = sample_reference(reference, rate, seed=seed)
    keep = RigModel.default().reachable_mask().ravel()[cells]
    return {"all_cells_psnr": render_psnr(reference, reconstruct(cells, values, valid=valid)),
            "reachable_only_psnr": render_psnr(reference, reconstruct(cells[keep], values[keep], valid=valid)),
            "reachable_share": float(keep.mean())}


def run(*, merl_dir, rate=DEFAULT_RATE, materials=common.SEED_MATERIALS, out=common.DEFAULT_OUT,
        command="gonio bench sim-quality", resume=False, tools_dir=None, runner=demo_run,
        reach=reachable_only, demo_runs=DEFAULT_DEMO_RUNS) -> dict:
    """Run the demo on every material, then time the default demo ``demo_runs`` times; returns the data."""
    materials = list(materials)
    paths = {name: common.table_path(name, merl_dir, tools_dir=tools_dir) for name in materials}
    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, rate=rate)
    data = {"bench": "sim-quality", "runs": [header],
            "config": {"rate": rate, "materials": materials, "demo_runs": int(demo_runs)},
            "results": [], "demo_timing": []}
    if resume and (old := files.load()) is not None:
        data["runs"] = list(old.get("runs", [])) + [header]
        data["results"] = [r for r in old.get("results", []) if r.get("material") in materials
                           and r.get("rate") == rate]
        data["demo_timing"] = [r for r in old.get("demo_timing", []) if r.get("rate") == rate][:demo_runs]
    done = {r["material"] for r in data["results"]}
    files.write(data, render_markdown(data))
    with common.progress_bar(total=len(materials), initial=len(done), desc="sim-quality", unit="run") as bar:
        for name in materials:
            if name in done:
                continue
            record = dict(runner(paths[name], rate), **reach(paths[name], rate), material=name, rate=rate)
            data["results"].append(common.restore_trial(record))
            common.log(f"{name}: metric 1 {fmt(record['render_psnr'])} dB from {record['readings']:,} readings "
                       f"in {record['seconds']:.0f} s")
            files.write(data, render_markdown(data))
            bar.update()
    # The README's own command, timed in fresh processes one after another (nothing else of the bench runs).
    while len(data["demo_timing"]) < demo_runs:
        record = dict(runner(None, rate), rate=rate)
        data["demo_timing"].append(common.restore_trial(record))
        common.log(f"gonio demo ({record.get('material')}): {record['seconds']:.1f} s")
        files.write(data, render_markdown(data))
    data["target"] = check_target(data)
    data["demo_target"] = check_demo_time(data)
    files.write(data, render_markdown(data))
    return data


def check_demo_time(data) -> dict:
    """Every timed default demo under TARGET_DEMO_SECONDS (the median is reported beside the worst)."""
    seconds = [r["seconds"] for r in data.get("demo_timing", [])]
    return {"target": f"gonio demo (built-in material, {percent(data['config']['rate'])}) in under "
                      f"{TARGET_DEMO_SECONDS:g} s, every run",
            "median": common.median(seconds) if seconds else None, "max": max(seconds) if seconds else None,
            "runs": len(seconds), "passed": (max(seconds) < TARGET_DEMO_SECONDS) if seconds else None}


def check_target(data) -> dict:
    result = next((r for r in data["results"] if r["material"] == TARGET_MATERIAL), None)
    value = None if result is None else result["render_psnr"]
    return {"target": f"Metric 1 of {TARGET_MATERIAL} at {percent(data['config']['rate'])} through the "
                      f"simulator >= {TARGET_DB:g} dB",
            "value": value, "passed": None if value is None else value >= TARGET_DB}


def render_markdown(data) -> str:
    rows = [(r["material"], f"{r['readings']:,} / {r['planned']:,}", fmt(r["render_psnr"]), fmt(r["paper_psnr"]),
             fmt(r["log_rmse"], ".4f"), fmt(r.get("all_cells_psnr")), fmt(r.get("reachable_only_psnr")),
             fmt(r["readings_per_s"], ".0f"), fmt(r["seconds"], ".0f"))
            for r in data["results"]]
    target = check_target(data)
    verdict = common.verdict(target["passed"], None if target["value"] is None else f"{target['value']:.2f} dB")
    timing = check_demo_time(data)
    timing_verdict = common.verdict(timing["passed"], None if timing["passed"] is None else (
        f"median {timing['median']:.1f} s, slowest {timing['max']:.1f} s, {timing['runs']} runs"))

    def part(record, key):
        return fmt((record.get("timings") or {}).get(key), ".1f")

    timing_rows = [(str(n + 1), r.get("material") or "?", f"{r['readings']:,}", fmt(r["seconds"], ".1f"),
                    part(r, "setup"), part(r, "acquisition"), fmt(r["readings_per_s"], ".0f"),
                    part(r, "final_reconstruction"))
                   for n, r in enumerate(data.get("demo_timing", []))]
    return "\n".join([
        "# The pipeline on the six seed materials, against the truth",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"Each row is one `gonio demo --material TABLE --rate {data['config']['rate']:g}` in a fresh process: "
        "a simulator replaying the table with its default noise (`gonio sim --speed 0`), a plan on the "
        "reference rig (cells it cannot reach are dropped and filled in by the reconstruction), acquisition "
        "over the serial protocol into SQLite, online `fast` reconstruction; scored against the clean table "
        "as in EVALUATION.md. Readings: stored of planned. The two columns after Metric 3 separate what the "
        "rig's reach costs: Metric 1 of a noise-free `fast` trial on the same rate's draw (as `gonio trial`), "
        "from every sampled cell and from the cells the rig can reach only.",
        "",
        markdown_table(["material", "readings", "Metric 1 (dB)", "Metric 2 (dB)", "Metric 3",
                        "noise-free, all cells", "noise-free, reachable only", "readings / s", "seconds"], rows),
        "",
        f"Target: {target['target']}: {verdict}.",
        "",
        "## How long `gonio demo` takes",
        "",
        "The README's command as it stands (`gonio demo --json`, the built-in material), each run in a fresh "
        "process after the rows above. Setup: planning while the simulator starts; acquisition: the run over "
        "the serial protocol with the previews; final: the last reconstruction, its scoring and the table "
        "written.",
        "",
        markdown_table(["run", "material", "readings", "seconds", "setup", "acquisition", "readings / s",
                        "final"], timing_rows),
        "",
        f"Target: {timing['target']}: {timing_verdict}.",
    ])
