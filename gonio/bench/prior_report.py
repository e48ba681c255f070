"""The report of ``gonio bench prior``: summaries per budget, reach and method, and issue 13's targets.

:func:`summarise` reduces the trials (mean over seeds per material first)
to the mean and the worst Metric 1 over the materials of each group: the
MERL folds (each material scored with the prior of the other folds) and
each test database (scored with the prior of all the MERL materials).
:func:`check_targets` judges the targets this study can judge, each
``PASS`` or ``FAIL`` when every material it covers has been measured and
``INCOMPLETE`` (with how it stands so far) otherwise:

- (a) reachable cells only, 5 %: ``prior`` within 3 dB of the all-cells
  ``fast`` figure on each seed material;
- (b) 0.1 % random: ``prior`` >= ``fast`` + 3 dB (mean over the MERL
  folds), and >= 45 dB on each seed material;
- (c) 20 optimal cells: ``prior`` >= ``pca`` (mean over the folds), and
  ``pca`` on the optimal cells > ``pca`` on 20 random cells (``r20``);
- (d) at 1 % and 5 %: ``prior`` never more than 0.5 dB below ``fast`` on
  any material of the folds or the test databases, at any reach measured;
- (e) at 5 %: median seconds of ``prior`` <= those of ``fast``.

:func:`render_markdown` writes the Markdown report from the JSON data.
"""

from __future__ import annotations

from ..reconstruction.sampling import percent
from . import common
from .common import fmt, markdown_table, mean, median

FOLDS = "merl folds"
TARGET_REACH_DB = 3.0
TARGET_GAIN_DB = 3.0
TARGET_SEED_DB = 45.0
TARGET_LOSS_DB = 0.5


def _group(t):
    return FOLDS if str(t["fold"]) != "all" else t["db"]


def per_material(trials) -> dict:
    """``{(group, material, budget, reach, method): {"render_psnr", "seconds", "seeds"}}``, means over seeds."""
    groups = {}
    for t in trials:
        groups.setdefault((_group(t), t["material"], t["budget"], t["reach"], t["method"]), []).append(t)
    return {key: {"render_psnr": mean(t["render_psnr"] for t in ts), "seconds": mean(t["seconds"] for t in ts),
                  "samples": mean(t["samples"] for t in ts), "seeds": len(ts)}
            for key, ts in groups.items()}


def summarise(data) -> dict:
    """``{(group, budget, reach, method): {"mean", "worst", "worst_material", "materials", "seconds_median"}}``."""
    values = per_material(data["trials"])
    by = {}
    for (group, material, budget, reach, method), v in values.items():
        by.setdefault((group, budget, reach, method), []).append((material, v))
    out = {}
    for key, items in by.items():
        worst = min(items, key=lambda item: item[1]["render_psnr"])
        out[key] = {"mean": mean(v["render_psnr"] for _, v in items), "worst": worst[1]["render_psnr"],
                    "worst_material": worst[0], "materials": len(items),
                    "samples": mean(v["samples"] for _, v in items),
                    "seconds_median": median(v["seconds"] for _, v in items)}
    return out


def _pool(data):
    return [name for _, name in data["config"]["pool"]]


def _seeds_in_pool(data):
    return [m for m in common.SEED_MATERIALS if m in set(_pool(data))]


def _target(tid, text, passed, complete, detail):
    return {"id": tid, "target": text, "passed": passed, "complete": complete, "detail": detail}


def status(target) -> str:
    """``PASS`` / ``FAIL`` for a complete target, ``INCOMPLETE`` (and how it stands) otherwise."""
    if target["passed"] is None:
        return "INCOMPLETE (not measured)"
    word = "PASS" if target["passed"] else "FAIL"
    return word if target["complete"] else f"INCOMPLETE (so far {word})"


def _paired(values, group, budget_a, reach_a, method_a, budget_b, reach_b, method_b, materials=None):
    """``{material: (a, b)}`` of the materials measured both ways."""
    out = {}
    for (g, material, budget, reach, method), v in values.items():
        if (g, budget, reach, method) == (group, budget_a, reach_a, method_a):
            other = values.get((group, material, budget_b, reach_b, method_b))
            if other is not None and (materials is None or material in materials):
                out[material] = (v["render_psnr"], other["render_psnr"])
    return out


def check_targets(data) -> list[dict]:
    """Targets (a)-(e) of issue 13 as this study measures them (see the module's docstring)."""
    values = per_material(data["trials"])
    pool, seeds = _pool(data), _seeds_in_pool(data)
    n_pool = len(pool)
    targets = []

    # (a)
    pairs = _paired(values, FOLDS, "0.05", "reachable", "prior", "0.05", "all", "fast", seeds)
    short = [f"{m} {a:.2f} vs {b:.2f}" for m, (a, b) in pairs.items() if a < b - TARGET_REACH_DB]
    targets.append(_target(
        "a", f"reachable cells only, 5 %: prior within {TARGET_REACH_DB:g} dB of all-cells fast on each seed material",
        None if not pairs else not short, bool(seeds) and len(pairs) == len(common.SEED_MATERIALS),
        f"{len(pairs)} of {len(common.SEED_MATERIALS)} seed materials measured"
        + "".join(f"; {m}: {a - b:+.2f} dB" for m, (a, b) in sorted(pairs.items()))))

    # (b)
    pairs = _paired(values, FOLDS, "0.001", "all", "prior", "0.001", "all", "fast")
    gain = mean(a - b for a, b in pairs.values())
    seed_values = {m: values[key]["render_psnr"] for m in seeds
                   if (key := (FOLDS, m, "0.001", "all", "prior")) in values}
    low = [f"{m} {v:.2f}" for m, v in seed_values.items() if v < TARGET_SEED_DB]
    targets.append(_target(
        "b", f"0.1 % random: prior >= fast + {TARGET_GAIN_DB:g} dB (mean over the MERL folds) and >= "
             f"{TARGET_SEED_DB:g} dB on each seed material",
        None if not pairs else (gain >= TARGET_GAIN_DB and not low),
        len(pairs) == n_pool and len(seed_values) == len(common.SEED_MATERIALS),
        f"mean gain {fmt(gain, '+.2f')} dB over {len(pairs)} of {n_pool} MERL materials; seed materials "
        f"({len(seed_values)} of {len(common.SEED_MATERIALS)}): "
        + (", ".join(f"{m} {v:.2f}" for m, v in seed_values.items()) or "none measured")
        + (f"; under {TARGET_SEED_DB:g} dB: " + ", ".join(low) if low else "")))

    # (c)
    vs_pca = _paired(values, FOLDS, "20", "all", "prior", "20", "all", "pca")
    vs_random = _paired(values, FOLDS, "20", "all", "pca", "r20", "all", "pca")
    prior_gain = mean(a - b for a, b in vs_pca.values())
    design_gain = mean(a - b for a, b in vs_random.values())
    targets.append(_target(
        "c", "20 optimal cells: prior >= pca (mean over the folds), and pca on optimal cells > pca on 20 random",
        None if not vs_pca or not vs_random else (prior_gain >= 0 and design_gain > 0),
        len(vs_pca) == n_pool and len(vs_random) == n_pool,
        f"prior - pca {fmt(prior_gain, '+.2f')} dB over {len(vs_pca)} of {n_pool}; pca optimal - random "
        f"{fmt(design_gain, '+.2f')} dB over {len(vs_random)} of {n_pool}"))

    # (d)
    groups = [(FOLDS, n_pool)] + [(db, data["config"].get("test_counts", {}).get(db, len(names)))
                                  for db, names in data["config"]["test"].items()]
    worst, measured, complete, losses = None, 0, True, 0
    for budget in ("0.01", "0.05"):
        for reach in data["config"]["reaches"]:
            for group, expected in groups:
                pairs = _paired(values, group, budget, reach, "prior", budget, reach, "fast")
                if reach == "all" and len(pairs) < expected:
                    complete = False
                for m, (a, b) in pairs.items():
                    measured += 1
                    losses += a < b - TARGET_LOSS_DB
                    if worst is None or a - b < worst[0]:
                        worst = (a - b, f"{group} {m} {percent(float(budget))} {reach}")
    targets.append(_target(
        "d", f"at 1 % and 5 %: prior never more than {TARGET_LOSS_DB:g} dB below fast on any material",
        None if worst is None else losses == 0, complete and "all" in data["config"]["reaches"],
        f"{measured} comparisons, {losses} lose more than {TARGET_LOSS_DB:g} dB; worst prior - fast "
        + (f"{worst[0]:+.2f} dB ({worst[1]})" if worst else "not measured")))

    # (e)
    fast = [v["seconds"] for (g, _, b, r, meth), v in values.items()
            if (g, b, r, meth) == (FOLDS, "0.05", "all", "fast")]
    prior = [v["seconds"] for (g, _, b, r, meth), v in values.items()
             if (g, b, r, meth) == (FOLDS, "0.05", "all", "prior")]
    fast_s, prior_s = median(fast), median(prior)
    targets.append(_target(
        "e", "5 %: prior no slower than fast (median seconds)",
        None if fast_s is None or prior_s is None else prior_s <= fast_s,
        len(fast) == n_pool and len(prior) == n_pool,
        f"median prior {fmt(prior_s)} s over {len(prior)}, fast {fmt(fast_s)} s over {len(fast)}; from the sweep's "
        "trials, run concurrently on the cluster's workers (not alternating runs on an idle machine)"))
    return targets


def _budget_label(budget):
    if budget.startswith("r"):
        return f"{budget[1:]} random cells"
    if budget.isdigit():
        return f"{budget} optimal cells"
    return f"{percent(float(budget))} random"


def render_markdown(data) -> str:
    """The report of :func:`gonio.bench.prior_study.run`'s data (partial data gives a partial report)."""
    config = data["config"]
    summary = summarise(data)
    targets = data.get("targets") or check_targets(data)
    header = data["runs"][-1]
    out = [
        "# Prior study: held-out `fast`, `pca` and `prior` over the MERL folds and the test databases",
        "",
        common.header_markdown(header, data["runs"]),
        "",
        f"{config['folds']} folds over {len(config['pool'])} MERL materials (a fixed split, seed "
        "materials not special); each fold's materials are scored with a prior trained on the other folds' "
        "materials" + ("" if not config["test"] else ", and " + ", ".join(config["test"])
                       + " with the prior of all of them")
        + f"; priors of {config['components']} components. Budgets: "
        + ", ".join(_budget_label(b) for b in config["budgets"]) + "; reach: " + ", ".join(config["reaches"])
        + "; seeds: " + str(config["seeds"]) + " (optimal budgets: seed 0). Metric 1 (render PSNR, dB) as in "
        "EVALUATION.md; a reachable rate draws at the rate over every valid cell and measures the reachable "
        "ones. The test tables are neural fits of measured data, smoother than raw measurements.",
    ]
    if config.get("fold_materials") or config.get("materials") or config.get("test_materials"):
        out += ["", "Reduced sweep: " + "; ".join(part for part in (
            f"first {config['fold_materials']} materials of each fold" if config.get("fold_materials") else "",
            f"MERL materials {', '.join(config['materials'])}" if config.get("materials") else "",
            f"first {config['test_materials']} materials of each test database"
            if config.get("test_materials") else "") if part) + "."]
    if data.get("failures"):
        out += ["", f"**{len(data['failures'])} trials failed** (not in the tables; `--resume` runs them again); "
                f"first: {data['failures'][0]['trial']}: {data['failures'][0]['error']}"]

    out += ["", "## Targets", ""]
    out += [f"- ({t['id']}) **{status(t)}** {t['target']}: {t['detail']}" for t in targets]

    methods = config["methods"]
    groups = [FOLDS] + list(config["test"])
    for group in groups:
        rows = []
        for budget in config["budgets"]:
            for reach in config["reaches"]:
                cells = [summary.get((group, budget, reach, m)) for m in methods]
                if not any(cells):
                    continue
                count = max(c["materials"] for c in cells if c)
                samples = next(c["samples"] for c in cells if c)
                row = [_budget_label(budget), reach, fmt(samples, ",.0f")]
                for c in cells:
                    row += [fmt(c["mean"]) if c else "–",
                            f"{fmt(c['worst'])} ({c['worst_material']})" if c else "–"]
                rows.append(row + [count])
        headers = ["budget", "reach", "cells measured"] + [f"{m} {w}" for m in methods for w in ("mean", "worst")]
        out += ["", f"## Metric 1 (dB): {group}", ""]
        out.append(markdown_table(headers + ["materials"], rows, left=2) if rows else "Nothing measured yet.")

    values = per_material(data["trials"])
    seeds = _seeds_in_pool(data)
    rows = []
    for m in seeds:
        for budget in config["budgets"]:
            for reach in config["reaches"]:
                cells = [values.get((FOLDS, m, budget, reach, meth)) for meth in methods]
                if any(cells):
                    rows.append([m, _budget_label(budget), reach]
                                + [fmt(c["render_psnr"]) if c else "–" for c in cells])
    if rows:
        out += ["", "## Metric 1 (dB) of the seed materials (each held out by its fold)", "",
                markdown_table(["material", "budget", "reach"] + methods, rows, left=3)]

    rows = []
    for group in groups:
        for budget in config["budgets"]:
            for reach in config["reaches"]:
                cells = [summary.get((group, budget, reach, m)) for m in methods]
                if any(cells):
                    rows.append([group, _budget_label(budget), reach]
                                + [fmt(c["seconds_median"]) if c else "–" for c in cells])
    if rows:
        out += ["", "## Median seconds per reconstruction (concurrent workers; not a speed benchmark)", "",
                markdown_table(["group", "budget", "reach"] + methods, rows, left=3)]
    return "\n".join(out)
