"""``gonio bench paper-table``: the seed paper's table, gonio's ``fast`` against the ``paper`` baseline.

For every material, rate and seed, both methods reconstruct from the same
samples (the same seed draws the same cells) and are scored with the three
metrics of EVALUATION.md.  Metric 2 is set beside the seed's published
figures (:data:`PUBLISHED`).  Then a speed check (``fast`` and ``paper``
three times each at 5 % on dark-red-paint, alternating, medians) and a memory
check (peak resident memory of a fresh process running one ``fast`` 5 %
reconstruction).  The report ends with the project's targets, each PASS or
FAIL (:func:`check_targets`).

Results go to ``paper_table.json`` / ``paper_table.md``, rewritten after
every trial; ``resume=True`` keeps the trials already recorded.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

from ..reconstruction.paper import DEFAULT_PAPER_BLOCK
from ..reconstruction.sampling import DEFAULT_BLOCK, percent
from ..reconstruction.trial import format_block, run_trial
from . import common
from .common import fmt, markdown_table, mean, median

NAME = "paper_table"
METHODS = ("fast", "paper")

#: The seed's published figures (paper-style PSNR, dB), copied from EVALUATION.md.
PUBLISHED = {
    "dark-red-paint": {0.01: 45.04, 0.025: 49.54, 0.05: 51.46, 0.1: 52.33, 0.25: 52.48, 0.5: 52.91},
    "green-fabric": {0.01: 45.72, 0.025: 50.62, 0.05: 51.83, 0.1: 52.49, 0.25: 52.72, 0.5: 52.76},
    "blue-metallic-paint": {0.01: 41.58, 0.025: 47.58, 0.05: 51.71, 0.1: 52.51, 0.25: 52.62, 0.5: 52.64},
    "gold-paint": {0.01: 43.01, 0.025: 48.42, 0.05: 51.22, 0.1: 51.90, 0.25: 52.01, 0.5: 52.02},
    "fruitwood-241": {0.01: 41.68, 0.025: 44.73, 0.05: 50.26, 0.1: 51.82, 0.25: 52.11, 0.5: 52.15},
    "chrome-steel": {0.01: 26.92, 0.025: 35.36, 0.05: 43.20, 0.1: 47.20, 0.25: 48.86, 0.5: 48.99},
}

#: Speed check: material, rate and number of ``fast`` repetitions (median taken).
SPEED_MATERIAL = "dark-red-paint"
SPEED_RATE = 0.05
SPEED_REPEATS = 3

#: Targets (see :func:`check_targets`).
HEADLINE_RATES = (0.01, 0.025, 0.05)
MARGIN_DB = 3.0
TIME_LIMIT_S = 5.0
SPEEDUP = 10.0
MEMORY_LIMIT_BYTES = 1.5e9

_MEMORY_PROBE = """
import json, resource, sys
from gonio.reconstruction.merl import read_merl
from gonio.reconstruction.reconstruct import reconstruct
from gonio.reconstruction.trial import sample_reference
unit = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, KiB on Linux
reference = read_merl(sys.argv[1])
valid, cells, values = sample_reference(reference, float(sys.argv[2]), seed=0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * unit
reconstruct(cells, values, method="fast", valid=valid)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * unit
print(json.dumps({"peak_rss_bytes": peak, "before_reconstruction_rss_bytes": before}))
"""


def _rate_key(rate):
    return round(float(rate), 6)


def trial_key(record):
    """What identifies a trial: ``(material, rate, seed, method)``."""
    return (record["material"], _rate_key(record["rate"]), int(record["seed"]), record["method"])


def measure_peak_memory(table_file, rate=SPEED_RATE) -> dict:
    """Peak resident memory of a fresh Python process running one ``fast`` reconstruction.

    The process reads the table, samples it at ``rate`` (seed 0) and
    reconstructs; ``ru_maxrss`` is its high-water mark, imports and the
    reference table included, so it bounds what the reconstruction needs.
    """
    result = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, str(table_file), str(rate)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines()
        raise common.BenchError(f"memory probe failed: {lines[-1] if lines else 'no output'}")
    probe = json.loads(result.stdout.strip().splitlines()[-1])
    probe.update(material=SPEED_MATERIAL, rate=rate, method="fast",
                 how="ru_maxrss of a fresh subprocess (imports and reference table included)")
    return probe


def _new_data(header, materials, rates, seeds):
    return {
        "bench": "paper-table",
        "runs": [header],
        "config": {"materials": list(materials), "rates": list(rates), "seeds": seeds},
        "trials": [],
        "speed": None,
        "memory": None,
    }


def run(*, merl_dir, rates=common.PROTOCOL_RATES, seeds=1, materials=common.SEED_MATERIALS,
        out=common.DEFAULT_OUT, command="gonio bench paper-table", resume=False,
        remeasure_speed=False, trial=None, load=None, memory_probe=None) -> dict:
    """Run the benchmark (or what is left of it with ``resume``) and write the report.

    Parameters
    ----------
    merl_dir : path
        Folder of ``<material>.binary`` tables; missing ones are written
        there from the shipped materials (:func:`common.table_path`).
    rates, seeds, materials
        The grid of trials; seeds ``0 .. seeds - 1``.
    out : path
        Folder of ``paper_table.json`` and ``paper_table.md``.
    command : str
        The command line, for the header.
    resume : bool
        Keep the trials (and speed and memory checks) already in the JSON.
    remeasure_speed : bool
        With ``resume``: time the speed check again, ``paper`` included, on
        an otherwise idle machine, instead of reusing the table's trials
        (whose times depend on whatever else ran during a long bench).
    trial, load, memory_probe : callables, optional
        ``trial(reference, rate, seed=, method=, progress=) -> (record, table)``
        (default :func:`run_trial`), ``load(material) -> table`` and
        ``memory_probe() -> dict``; replaceable for tests.

    Returns
    -------
    dict
        What was written to the JSON file (with ``targets``).
    """
    materials = list(materials)
    trial = run_trial if trial is None else trial
    rates = [float(r) for r in rates]
    if seeds < 1:
        raise common.BenchError(f"--seeds {seeds}: need at least 1 seed")
    if load is None:
        # Every table first (generating missing ones), so a bad name fails now, not hours in.
        for name in dict.fromkeys([*materials, SPEED_MATERIAL]):
            common.table_path(name, merl_dir)

        def load(name):
            return common.load_table(name, merl_dir)
    if memory_probe is None:
        def memory_probe():
            return measure_peak_memory(common.table_path(SPEED_MATERIAL, merl_dir))

    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, seeds=seeds)
    data = _new_data(header, materials, rates, seeds)
    wanted = {(m, _rate_key(r), s, method)
              for m in materials for r in rates for s in range(seeds) for method in METHODS}
    if resume and (old := files.load()) is not None:
        data["runs"] = list(old.get("runs", [])) + [header]
        data["trials"] = [common.restore_trial(t) for t in old.get("trials", [])
                          if trial_key(t) in wanted]
        data["speed"] = None if remeasure_speed else old.get("speed")
        data["memory"] = None if remeasure_speed else old.get("memory")
    done = {trial_key(t) for t in data["trials"]}
    todo = [(m, r, s, method) for m in materials for r in rates for s in range(seeds)
            for method in METHODS if (m, _rate_key(r), s, method) not in done]

    def save():
        data["targets"] = check_targets(data)
        files.write(data, render_markdown(data))

    extra_steps = (data["speed"] is None) * SPEED_REPEATS * len(METHODS) + (data["memory"] is None)
    references = {}

    def reference(name):
        if name not in references:
            references.clear()  # one table in memory at a time
            references[name] = load(name)
        return references[name]

    def one_trial(material, rate, seed, method):
        with common.fraction_bar(f"{material} {percent(rate)} {method}", position=1) as progress:
            record, _ = trial(reference(material), rate, seed=seed, method=method, progress=progress)
        record = dict(record, material=material)
        common.log(f"{material} {percent(rate)} seed {seed} {method}: "
                   f"metric 1 {fmt(record['render_psnr'])} dB, metric 2 {fmt(record['paper_psnr'])} dB, "
                   f"{record['seconds']:.1f} s")
        return record

    save()
    with common.progress_bar(total=len(todo) + extra_steps, desc="paper-table", unit="step") as bar:
        for material, rate, seed, method in todo:
            data["trials"].append(one_trial(material, rate, seed, method))
            save()
            bar.update()

        if data["speed"] is None:
            # Both methods timed in the same stretch, alternating, so a change
            # in the machine's load falls on both rather than on one.
            seconds = {"fast": [], "paper": []}
            load_before = os.getloadavg()[0]
            for _ in range(SPEED_REPEATS):
                for method in METHODS:
                    seconds[method].append(one_trial(SPEED_MATERIAL, SPEED_RATE, 0, method)["seconds"])
                    bar.update()
            data["speed"] = {
                "material": SPEED_MATERIAL,
                "rate": SPEED_RATE,
                "fast_seconds": seconds["fast"],
                "fast_median_seconds": median(seconds["fast"]),
                "paper_seconds_runs": seconds["paper"],
                "paper_seconds": median(seconds["paper"]),
                "paper_source": f"median of {SPEED_REPEATS} runs, alternating with fast",
                "speedup": median(seconds["paper"]) / median(seconds["fast"]),
                # paper's worker processes suffer more from other work than fast's threads
                "load_average": [load_before, os.getloadavg()[0]],
            }
            save()

        if data["memory"] is None:
            references.clear()
            data["memory"] = memory_probe()
            bar.update()
            save()
    return data


# --------------------------------------------------------------------------- report


def summarise(trials) -> dict:
    """Mean over seeds of each metric and of the time, per ``(material, rate, method)``.

    Returns ``{(material, rate, method): {"render_psnr", "paper_psnr",
    "log_rmse", "seconds", "seeds"}}`` with ``rate`` rounded as in
    :func:`trial_key`.
    """
    groups = {}
    for t in trials:
        groups.setdefault((t["material"], _rate_key(t["rate"]), t["method"]), []).append(t)
    return {
        key: {
            **{m: mean(t[m] for t in group) for m in ("render_psnr", "paper_psnr", "log_rmse", "seconds")},
            "seeds": len(group),
        }
        for key, group in groups.items()
    }


def _cells(data):
    """``(material, rate)`` pairs of the configuration, in report order."""
    config = data["config"]
    return [(m, _rate_key(r)) for m in config["materials"] for r in config["rates"]]


def _get(summary, material, rate, method, metric):
    entry = summary.get((material, rate, method))
    return None if entry is None else entry[metric]


def _diff(a, b):
    return None if a is None or b is None else a - b


def _status(passed, complete):
    if passed is None:
        return "n/a"
    return ("PASS" if passed else "FAIL") + ("" if complete else " (incomplete)")


def check_targets(data) -> list[dict]:
    """The project's five targets, each ``{"id", "target", "passed", "complete", "detail"}``.

    ``passed`` is ``None`` when nothing has been measured for the target yet;
    ``complete`` says whether every material and rate it covers (all six
    seed materials at the rates concerned) has been measured.

    (a) fast Metric 2 >= the published figure at every material and rate;
    (b) the mean over the six materials of fast Metric 2 minus published is
        >= 3 dB at 1 %, 2.5 % and 5 %;
    (c) fast Metric 1 >= paper Metric 1 + 3 dB for every material at 1 %,
        2.5 % and 5 %, and never below paper at any rate;
    (d) the median ``fast`` time at 5 % is <= 5 s and >= 10x faster than
        ``paper``;
    (e) the peak memory of a ``fast`` reconstruction is under 1.5 GB
        (1.5e9 bytes).
    """
    summary = summarise(data["trials"])
    all_rates = sorted({r for table in PUBLISHED.values() for r in table})
    targets = []

    # (a)
    compared, failures = 0, []
    for material, table in PUBLISHED.items():
        for rate, published in table.items():
            value = _get(summary, material, rate, "fast", "paper_psnr")
            if value is not None:
                compared += 1
                if value < published:
                    failures.append(f"{material} {percent(rate)}: {value:.2f} < {published:.2f}")
    total = sum(len(t) for t in PUBLISHED.values())
    targets.append({
        "id": "a",
        "target": "fast Metric 2 >= the seed's published figure for every material and rate",
        "passed": None if compared == 0 else not failures,
        "complete": compared == total,
        "detail": (f"{compared - len(failures)} of {compared} measured cells pass ({total} in the table)"
                   + ("; below: " + "; ".join(failures) if failures else "")),
    })

    # (b)
    parts, passed, complete = [], [], True
    for rate in HEADLINE_RATES:
        margins = [_diff(_get(summary, m, rate, "fast", "paper_psnr"), PUBLISHED[m][rate]) for m in PUBLISHED]
        margins = [x for x in margins if x is not None]
        complete &= len(margins) == len(PUBLISHED)
        if margins:
            value = mean(margins)
            passed.append(value >= MARGIN_DB)
            parts.append(f"{percent(rate)}: {value:+.2f} dB over {len(margins)} materials")
        else:
            parts.append(f"{percent(rate)}: not measured")
    targets.append({
        "id": "b",
        "target": f"mean over the six of fast Metric 2 - published >= {MARGIN_DB:g} dB at 1 %, 2.5 %, 5 %",
        "passed": all(passed) if passed else None,
        "complete": complete,
        "detail": "; ".join(parts),
    })

    # (c)
    compared, complete, failures = 0, True, []
    for material in PUBLISHED:
        for rate in all_rates:
            fast = _get(summary, material, rate, "fast", "render_psnr")
            paper = _get(summary, material, rate, "paper", "render_psnr")
            if fast is None or paper is None:
                complete = False
                continue
            compared += 1
            need = paper + MARGIN_DB if rate in HEADLINE_RATES else paper
            if not fast >= need:
                failures.append(f"{material} {percent(rate)}: {fast:.2f} vs paper {paper:.2f}")
    targets.append({
        "id": "c",
        "target": (f"fast Metric 1 >= paper + {MARGIN_DB:g} dB for every material at 1 %, 2.5 %, 5 %, "
                   "and never below paper at any rate"),
        "passed": None if compared == 0 else not failures,
        "complete": complete,
        "detail": (f"{compared - len(failures)} of {compared} measured cells pass"
                   + ("; short: " + "; ".join(failures) if failures else "")),
    })

    # (d)
    speed = data.get("speed")
    if speed:
        fast, ratio = speed["fast_median_seconds"], speed["speedup"]
        targets.append({
            "id": "d",
            "target": f"fast median time at 5 % <= {TIME_LIMIT_S:g} s and >= {SPEEDUP:g}x faster than paper",
            "passed": fast <= TIME_LIMIT_S and ratio >= SPEEDUP,
            "complete": True,
            "detail": f"fast {fast:.2f} s (median of {len(speed['fast_seconds'])}), "
                      f"paper {speed['paper_seconds']:.1f} s: {ratio:.1f}x",
        })
    else:
        targets.append({"id": "d", "target": f"fast median time at 5 % <= {TIME_LIMIT_S:g} s and "
                        f">= {SPEEDUP:g}x faster than paper", "passed": None, "complete": False,
                        "detail": "not measured yet"})

    # (e)
    memory = data.get("memory")
    targets.append({
        "id": "e",
        "target": "peak memory of the fast reconstruction under 1.5 GB",
        "passed": None if not memory else memory["peak_rss_bytes"] < MEMORY_LIMIT_BYTES,
        "complete": bool(memory),
        "detail": (f"{memory['peak_rss_bytes'] / 1e9:.2f} GB peak RSS of a fresh process "
                   f"({memory['before_reconstruction_rss_bytes'] / 1e9:.2f} GB before reconstructing)"
                   if memory else "not measured yet"),
    })
    return targets


def render_markdown(data) -> str:
    """The report of :func:`run`'s data (partial data gives a partial report)."""
    summary = summarise(data["trials"])
    config = data["config"]
    header = data["runs"][-1]
    targets = data.get("targets") or check_targets(data)
    cells = _cells(data)
    done = sum(1 for m, r in cells for method in METHODS if (m, r, method) in summary)

    out = [
        "# Paper table: gonio `fast` against the seed's `paper` method",
        "",
        common.header_markdown(header, data["runs"]),
        "",
        (f"Seeds: {config['seeds']} (figures are means over seeds 0..{config['seeds'] - 1}). "
         if config["seeds"] > 1 else "Seeds: 1 (seed 0). ") +
        "Both methods reconstruct from the same samples: round(rate x valid cells), drawn per "
        f"{format_block(DEFAULT_BLOCK)} block; `paper` solves on {format_block(DEFAULT_PAPER_BLOCK)} "
        "blocks. Metrics as in EVALUATION.md.",
    ]
    if done < 2 * len(cells) or not data.get("speed") or not data.get("memory"):
        out += ["", f"**Partial results**: {done} of {2 * len(cells)} material/rate/method "
                "combinations measured so far."]

    out += ["", "## Targets", ""]
    for t in targets:
        out.append(f"- ({t['id']}) **{_status(t['passed'], t['complete'])}** {t['target']}: {t['detail']}")
    measured = [t["passed"] for t in targets]
    overall = all(p is True for p in measured) and all(t["complete"] for t in targets)
    out += ["", f"All targets: **{'PASS' if overall else ('FAIL' if False in measured else 'incomplete')}**"]

    rows = []
    for m, r in cells:
        fast, paper = _get(summary, m, r, "fast", "paper_psnr"), _get(summary, m, r, "paper", "paper_psnr")
        published = PUBLISHED.get(m, {}).get(r)
        entry = summary.get((m, r, "fast"))
        rows.append([m, percent(r), fmt(fast), fmt(paper), fmt(published), fmt(_diff(fast, published), "+.2f"),
                     fmt(_diff(paper, published), "+.2f"), entry["seeds"] if entry else 0])
    out += ["", "## Metric 2: paper-style PSNR (dB) against the published figures", "",
            markdown_table(["material", "rate", "fast", "paper", "published", "fast - published",
                            "paper - published", "seeds"], rows)]

    rows = []
    for r in [_rate_key(x) for x in config["rates"]]:
        m2 = [_diff(_get(summary, m, r, "fast", "paper_psnr"), PUBLISHED.get(m, {}).get(r))
              for m in config["materials"]]
        m1 = [_diff(_get(summary, m, r, "fast", "render_psnr"), _get(summary, m, r, "paper", "render_psnr"))
              for m in config["materials"]]
        m2, m1 = [x for x in m2 if x is not None], [x for x in m1 if x is not None]
        rows.append([percent(r), fmt(mean(m2), "+.2f"), len(m2), fmt(mean(m1), "+.2f"), len(m1)])
    out += ["", "Mean margins over the materials:", "",
            markdown_table(["rate", "Metric 2: fast - published", "materials",
                            "Metric 1: fast - paper", "materials"], rows)]

    rows = []
    for m, r in cells:
        fast, paper = _get(summary, m, r, "fast", "render_psnr"), _get(summary, m, r, "paper", "render_psnr")
        rows.append([m, percent(r), fmt(fast), fmt(paper), fmt(_diff(fast, paper), "+.2f")])
    out += ["", "## Metric 1: render PSNR (dB), the headline", "",
            markdown_table(["material", "rate", "fast", "paper", "fast - paper"], rows)]

    rows = [[m, percent(r), fmt(_get(summary, m, r, "fast", "log_rmse"), ".4f"),
             fmt(_get(summary, m, r, "paper", "log_rmse"), ".4f")] for m, r in cells]
    out += ["", "## Metric 3: cosine-weighted log RMSE (lower is better)", "",
            markdown_table(["material", "rate", "fast", "paper"], rows)]

    rows = []
    for m, r in cells:
        fast, paper = _get(summary, m, r, "fast", "seconds"), _get(summary, m, r, "paper", "seconds")
        ratio = paper / fast if fast and paper is not None else None
        rows.append([m, percent(r), fmt(fast), fmt(paper, ".1f"), fmt(ratio, ".1f")])
    out += ["", "## Reconstruction time (s, wall clock, reconstruction only)", "",
            markdown_table(["material", "rate", "fast", "paper", "paper / fast"], rows)]

    speed = data.get("speed")
    out += ["", "## Speed check", ""]
    if speed:
        out.append(f"`fast` at {percent(speed['rate'])} on {speed['material']}, {len(speed['fast_seconds'])} runs: "
                   + ", ".join(f"{s:.2f}" for s in speed["fast_seconds"])
                   + f" s (median {speed['fast_median_seconds']:.2f} s); `paper` there: "
                   + ("".join(f"{s:.1f}, " for s in speed["paper_seconds_runs"])[:-2] + " s, "
                      if speed.get("paper_seconds_runs") else "")
                   + f"{speed['paper_seconds']:.1f} s ({speed['paper_source']}); speed-up {speed['speedup']:.1f}x."
                   + (" Load average (1 min) before and after: {:.2f}, {:.2f}; other work on the machine slows "
                      "paper's worker processes more than fast.".format(*speed["load_average"])
                      if speed.get("load_average") else ""))
    else:
        out.append("Not measured yet.")
    memory = data.get("memory")
    out += ["", "## Peak memory", ""]
    if memory:
        out.append(f"`fast` at {percent(memory['rate'])} on {memory['material']}: "
                   f"{memory['peak_rss_bytes'] / 1e9:.2f} GB ({memory['how']}).")
    else:
        out.append("Not measured yet.")
    return "\n".join(out)
