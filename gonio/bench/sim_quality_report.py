"""The targets and the Markdown report of ``gonio bench sim-quality`` (:mod:`gonio.bench.sim_quality`).

Targets (the measurement-grade readings issue; each ``check_*`` returns
``{"target", "value", "passed", ...}``, ``passed`` None when not measured):

* (a) every row's Metric 1 within :data:`TARGET_GAP_DB` of the noise-free
  trial on the same reachable cells (:func:`check_gap`);
* (b) the default (auto) exposure plan's estimated rig time at most
  :data:`TARGET_TIME_RATIO` times the fixed 10 ms plan's (:func:`check_time_ratio`);
* (c) every row's estimate of its final table within :data:`TARGET_ESTIMATE_DB`
  of the true Metric 1 (:func:`check_estimate`);
* (d) a run with the lamp drifting within :data:`TARGET_DRIFT_DB` of the same
  run without (:func:`check_drift`);
* (the learned prior issue's (f)) every seed material at least
  :data:`TARGET_SEED_DB` (:func:`check_seed_floor`);
* the README's ``gonio demo`` under :data:`TARGET_DEMO_SECONDS` every time
  (:func:`check_demo_time`), and dark-red-paint at least :data:`TARGET_DB`
  (:func:`check_target`, the service issue's).
"""

from __future__ import annotations

import math

from ..reconstruction.sampling import percent
from . import common
from .common import fmt, markdown_table

TARGET_MATERIAL = "dark-red-paint"
SEEDS = common.SEED_MATERIALS
TARGET_DB = 40.0
TARGET_DEMO_SECONDS = 60.0
TARGET_GAP_DB = 2.0
TARGET_TIME_RATIO = 1.15
TARGET_ESTIMATE_DB = 2.0
TARGET_DRIFT_DB = 1.0
TARGET_SEED_DB = 50.0
#: The policy labels of the time-ratio target: the baseline and the default.
BASELINE_POLICY, DEFAULT_POLICY = "fixed 10 ms", "auto (default)"


def _finite(value):
    return value is not None and math.isfinite(value)


def gap(record):
    """Noise-free reachable-only trial minus the demo's Metric 1 (dB), None when either is missing."""
    ceiling, value = record.get("reachable_only_psnr"), record.get("render_psnr")
    return ceiling - value if _finite(ceiling) and _finite(value) else None


def estimate_error(record):
    """The run's estimate of its final table minus the true Metric 1 (dB), None when not estimated."""
    estimate, value = record.get("estimated_render_psnr"), record.get("render_psnr")
    return estimate - value if _finite(estimate) and _finite(value) else None


def _every_row(data, measure, limit, what, one_sided=False):
    """The worst row of ``measure`` against ``limit``: by value when ``one_sided`` (below is fine), else by size."""
    values = [(r["material"], measure(r)) for r in data.get("results", [])]
    known = [(name, v) for name, v in values if v is not None]
    size = (lambda v: v) if one_sided else abs
    worst = max(known, key=lambda item: size(item[1]), default=(None, None))
    passed = None if not values or len(known) < len(values) else all(size(v) <= limit for _, v in known)
    return {"target": what, "value": worst[1], "worst_material": worst[0],
            "mean": common.mean([abs(v) for _, v in known]) if known else None, "rows": len(values),
            "measured": len(known), "passed": passed}


def check_gap(data) -> dict:
    return _every_row(data, gap, TARGET_GAP_DB,
                      f"(a) every row's Metric 1 within {TARGET_GAP_DB:g} dB of the noise-free trial on the same "
                      "reachable cells", one_sided=True)


def check_estimate(data) -> dict:
    return _every_row(data, estimate_error, TARGET_ESTIMATE_DB,
                      f"(c) every row: |estimate of the final table - true Metric 1| <= {TARGET_ESTIMATE_DB:g} dB")


def check_time_ratio(data) -> dict:
    by_label = {r["policy"]: r for r in data.get("policies", [])}
    base, chosen = by_label.get(BASELINE_POLICY), by_label.get(DEFAULT_POLICY)
    ratio = None
    if base and chosen and base.get("plan_seconds") and chosen.get("plan_seconds") is not None:
        ratio = chosen["plan_seconds"] / base["plan_seconds"]
    return {"target": f"(b) the default exposure plan's estimated rig time at most {TARGET_TIME_RATIO:g}x the "
                      "fixed 10 ms plan's", "value": ratio,
            "passed": None if ratio is None else ratio <= TARGET_TIME_RATIO}


def check_drift(data) -> dict:
    rows = {r["material"]: r for r in data.get("results", [])}
    diffs = [(r["material"], r["render_psnr"] - rows[r["material"]]["render_psnr"])
             for r in data.get("drift", []) if r["material"] in rows]
    worst = max(diffs, key=lambda item: abs(item[1]), default=(None, None))
    return {"target": f"(d) a run with lamp drift {data['config'].get('drift', 0):g}/h within "
                      f"{TARGET_DRIFT_DB:g} dB of the same run without", "value": worst[1],
            "worst_material": worst[0], "passed": None if not diffs else all(abs(d) <= TARGET_DRIFT_DB
                                                                             for _, d in diffs)}


def check_target(data) -> dict:
    result = next((r for r in data.get("results", []) if r["material"] == TARGET_MATERIAL), None)
    value = None if result is None else result["render_psnr"]
    return {"target": f"Metric 1 of {TARGET_MATERIAL} at {percent(data['config']['rate'])} through the "
                      f"simulator >= {TARGET_DB:g} dB",
            "value": value, "passed": None if value is None else value >= TARGET_DB}


def check_demo_time(data) -> dict:
    """Every timed default demo under TARGET_DEMO_SECONDS (the median is reported beside the worst)."""
    seconds = [r["seconds"] for r in data.get("demo_timing", [])]
    return {"target": f"gonio demo (built-in material, {percent(data['config']['rate'])}) in under "
                      f"{TARGET_DEMO_SECONDS:g} s, every run",
            "median": common.median(seconds) if seconds else None, "max": max(seconds) if seconds else None,
            "runs": len(seconds), "passed": (max(seconds) < TARGET_DEMO_SECONDS) if seconds else None}


def check_seed_floor(data) -> dict:
    """Every seed material's Metric 1 at least TARGET_SEED_DB (the lowest is the value)."""
    seeds = [(r["material"], r["render_psnr"]) for r in data.get("results", []) if r["material"] in SEEDS]
    worst = min(seeds, key=lambda item: item[1], default=(None, None))
    return {"target": f"(prior issue, f) every seed material >= {TARGET_SEED_DB:g} dB Metric 1",
            "value": worst[1], "worst_material": worst[0], "mean": common.mean([v for _, v in seeds]) if seeds
            else None, "passed": None if len(seeds) < len(SEEDS) else worst[1] >= TARGET_SEED_DB}


def check_all(data) -> dict:
    """Every target of the bench, by name."""
    return {"gap": check_gap(data), "time_ratio": check_time_ratio(data), "estimate": check_estimate(data),
            "drift": check_drift(data), "dark_red": check_target(data), "demo_time": check_demo_time(data),
            "seed_floor": check_seed_floor(data)}


def _hours(seconds):
    return fmt(None if seconds is None else seconds / 3600.0, ".2f")


def _dim_share(record):
    exposures = record.get("exposures") or {}
    return fmt(exposures.get("dim_share") if isinstance(exposures, dict) else None, ".1%")


def budget_table(data):
    """``(headers, rows, lines)`` of the budget study: per seed its Metric 1 and gap to the noise-free ceiling
    at each budget, the rig hours each budget took, and per budget how many seeds are within the gap target."""
    budgets = data["config"].get("budgets") or []
    ceiling = {r["material"]: r.get("reachable_only_psnr") for r in data.get("results", [])}
    cell = {(r["material"], r["budget"]): r for r in data.get("budgets", [])}
    names = [m for m in data["config"].get("budget_materials", []) if any((m, b) in cell for b in budgets)]
    gaps = {key: gap({"render_psnr": r["render_psnr"], "reachable_only_psnr": ceiling.get(key[0])})
            for key, r in cell.items()}

    def shown(key):
        if key not in cell:
            return "–"
        return fmt(cell[key]["render_psnr"]) + ("" if gaps[key] is None else f" ({gaps[key]:+.2f})")

    rows = [(name, fmt(ceiling.get(name)), *(shown((name, b)) for b in budgets)) for name in names]
    hours = [common.median([r["rig_hours"] for (_, b), r in cell.items() if b == budget and r.get("rig_hours")])
             for budget in budgets]
    rows.append(("rig hours", "–", *(fmt(h, ".2f") if h is not None else "–" for h in hours)))
    lines = []
    for budget in budgets:
        known = [gaps[(n, budget)] for n in names if gaps.get((n, budget)) is not None]
        if known:
            within = sum(g <= TARGET_GAP_DB for g in known)
            lines.append(f"- budget {budget:g}x: {within} of {len(known)} within {TARGET_GAP_DB:g} dB of the "
                         f"ceiling; worst gap {max(known):+.2f} dB, mean {common.mean(known):+.2f} dB.")
    headers = ["material", "noise-free, reachable only", *(f"budget {b:g}x: Metric 1 (gap)" for b in budgets)]
    return headers, rows, lines


def _worst_and_mean(check, unit="dB"):
    if check["value"] is None:
        return "not measured"
    return (f"worst {check['value']:+.2f} {unit} ({check['worst_material']}), mean |x| {check['mean']:.2f} {unit} "
            f"over {check['measured']} of {check['rows']} rows: {common.verdict(check['passed'])}")


def render_markdown(data) -> str:
    rate = data["config"]["rate"]
    rows = [(r["material"], r.get("method", "fast"), f"{r['readings']:,} / {r['planned']:,}", fmt(r["render_psnr"]),
             fmt(r["paper_psnr"]), fmt(r["log_rmse"], ".4f"), fmt(r.get("all_cells_psnr")),
             fmt(r.get("reachable_only_psnr")), fmt(r.get("prior_reachable_only_psnr")), fmt(gap(r)),
             fmt(r.get("estimated_render_psnr")), fmt(estimate_error(r), "+.2f"),
             _hours(r.get("rig_seconds")), fmt(r["readings_per_s"], ".0f"), fmt(r["seconds"], ".0f"))
            for r in data.get("results", [])]
    targets = check_all(data)
    by_material = {r["material"]: r for r in data.get("results", [])}
    drift_rows = [(r["material"], fmt(by_material.get(r["material"], {}).get("render_psnr")),
                   fmt(r["render_psnr"]), fmt(r["render_psnr"] - by_material[r["material"]]["render_psnr"], "+.2f")
                   if r["material"] in by_material else "–", fmt(r.get("estimated_render_psnr")))
                  for r in data.get("drift", [])]
    base = next((r for r in data.get("policies", []) if r["policy"] == BASELINE_POLICY), None)
    policy_rows = [(r["policy"], " ".join(r.get("options") or []) or "(none)", _hours(r.get("plan_seconds")),
                    fmt(r["plan_seconds"] / base["plan_seconds"], ".3f") if base and r.get("plan_seconds") else "–",
                    _hours(r.get("rig_seconds")), fmt(r["render_psnr"]), fmt(r.get("estimated_render_psnr")))
                   for r in data.get("policies", [])]
    demo = targets["demo_time"]
    timing_verdict = common.verdict(demo["passed"], None if demo["passed"] is None else (
        f"median {demo['median']:.1f} s, slowest {demo['max']:.1f} s, {demo['runs']} runs"))

    def part(record, key):
        return fmt((record.get("timings") or {}).get(key), ".1f")

    timing_rows = [(str(n + 1), r.get("material") or "?", f"{r['readings']:,}", fmt(r["seconds"], ".1f"),
                    part(r, "setup"), part(r, "acquisition"), fmt(r["readings_per_s"], ".0f"),
                    part(r, "final_reconstruction"))
                   for n, r in enumerate(data.get("demo_timing", []))]
    ratio, drift = targets["time_ratio"], targets["drift"]
    dark_red = targets["dark_red"]
    budget_headers, budget_rows, budget_lines = budget_table(data)
    return "\n".join([
        "# The pipeline on measured and built-in materials, against the truth",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"Each row is one `gonio demo --material TABLE --rate {rate:g}` in a fresh process: a simulator replaying "
        "the table with its default noise (`gonio sim --speed 0`), a plan on the reference rig with the default "
        "exposure policy (cells the rig cannot reach are dropped and filled in by the reconstruction), "
        "acquisition over the serial protocol into SQLite, online `fast` previews and the final table by the "
        "method shown (`prior`: with the default prior, trained without the six seeds); scored against the clean "
        "table as in EVALUATION.md. Readings: stored of planned. Noise-free columns: Metric 1 of a noise-free "
        "`fast` trial on the same rate's draw (as `gonio trial`), from every sampled cell and from the cells the "
        "rig can reach only (the ceiling without prior knowledge), and the latter by `prior`; gap: the `fast` "
        "ceiling minus the demo's Metric 1. "
        "Estimate: the run's own estimate of its final table's Metric 1 (no ground truth used), and its error. "
        "Rig hours: what the run's moves, exposures and readouts would take on the real rig.",
        "",
        markdown_table(["material", "method", "readings", "Metric 1 (dB)", "Metric 2 (dB)", "Metric 3",
                        "noise-free, all cells", "noise-free, reachable only", "noise-free prior, reachable only",
                        "gap (dB)", "estimate (dB)",
                        "estimate - truth", "rig hours", "readings / s", "seconds"], rows),
        "",
        f"- {targets['gap']['target']}: {_worst_and_mean(targets['gap'])}.",
        f"- {targets['estimate']['target']}: {_worst_and_mean(targets['estimate'])}.",
        f"- {dark_red['target']}: {common.verdict(dark_red['passed'], fmt(dark_red['value']) + ' dB')}.",
        f"- {targets['seed_floor']['target']}: " + common.verdict(
            targets["seed_floor"]["passed"], None if targets["seed_floor"]["value"] is None else
            f"lowest {targets['seed_floor']['value']:.2f} dB ({targets['seed_floor']['worst_material']}), mean "
            f"{targets['seed_floor']['mean']:.2f} dB") + ".",
        "",
        "## Lamp drift",
        "",
        f"The same demo with the simulator's lamp drifting {data['config'].get('drift', 0):g} per hour of its clock "
        "(`gonio demo --drift`); the run's periodic lamp references, interpolated in time, correct it.",
        "",
        markdown_table(["material", "Metric 1 without drift", "with drift", "difference", "estimate (dB)"],
                       drift_rows),
        "",
        f"Target {drift['target']}: {common.verdict(drift['passed'], fmt(drift['value'], '+.2f') + ' dB worst')}.",
        "",
        "## Exposure policies",
        "",
        f"`gonio demo` on {data['config'].get('tradeoff_material')} (a tuning material: no target above scores it) "
        "with each policy; plan hours: the plan's estimated rig time (`gonio plan` with the same options; for "
        "auto the bound its time budget enforces), used: what the run's moves, exposures and readouts took.",
        "",
        markdown_table(["policy", "options", "plan hours", "x fixed 10 ms", "used rig hours", "Metric 1 (dB)",
                        "estimate (dB)"], policy_rows),
        "",
        f"Target {ratio['target']}: {common.verdict(ratio['passed'], fmt(ratio['value'], '.3f') + 'x')}.",
        "",
        "## Exposure budget and the gap to the noise-free ceiling",
        "",
        "Each seed read as `gonio demo --exposure-budget B` would read it (`gonio trial --sensor default "
        "--exposure auto --exposure-budget B`: the same plan, policy, lamp references and simulator noise, run "
        "in-process) and reconstructed by the default method; in brackets the gap to the noise-free reachable "
        "ceiling of the first table, as in target (a). The budget is the plan's rig time over the fixed 10 ms "
        "plan's: the default is target (b)'s bound. Rig hours: the median over the seeds of what the run would "
        "take.",
        "",
        markdown_table(budget_headers, budget_rows) if budget_rows[:-1] else "(not measured)",
        "",
        *budget_lines,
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
        f"Target: {demo['target']}: {timing_verdict}.",
    ])
