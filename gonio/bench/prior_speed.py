"""``gonio bench prior-speed``: the combined method's time against ``fast``'s, alternating runs on this machine.

Issue 13, target (e): the combined method (``--method prior``) at 5 % no
slower than ``fast`` (medians of alternating runs, same machine; aim under
1 s on 2 cores).  ``gonio bench prior`` times its trials concurrently on a
dask cluster, which says nothing about one reconstruction's speed; this
bench runs one process, one reconstruction at a time: for each material
the same 5 % sample (seed 0) is reconstructed ``repeats`` times by each
method, alternating which goes first, with the default prior (trained
without the seed paper's six materials, so those are held out).  The
verdict is on the median of every run of each method, and each material's
medians are reported beside it.
"""

from __future__ import annotations

import os
import time

from . import common
from .common import fmt, markdown_table

NAME = "prior_speed"
DEFAULT_RATE = 0.05
DEFAULT_REPEATS = 3
METHODS = ("fast", "prior")
#: What the combined method may take against fast (medians): no slower.
TARGET_RATIO = 1.0
#: What the issue aims at beside the target (seconds, median of the combined method).
AIM_SECONDS = 1.0


def run(*, materials=common.SEED_MATERIALS, rate=DEFAULT_RATE, repeats=DEFAULT_REPEATS, out=common.DEFAULT_OUT,
        command="gonio bench prior-speed", timer=None) -> dict:
    """Time both methods ``repeats`` times per material, alternating; write ``prior_speed.json`` / ``.md``."""
    from ..reconstruction.materials import material_table
    from ..reconstruction.prior_store import default_prior
    from ..reconstruction.reconstruct import reconstruct
    from ..reconstruction.trial import sample_reference

    if repeats < 1:
        raise common.BenchError(f"--repeats {repeats}: need at least 1")
    timed_here = timer is None  # a test gives its own timer, which takes the material's name as its sample
    prior = default_prior(announce=common.log) if timed_here else None

    def time_one(method, sample):
        valid, cells, values = sample
        t0 = time.perf_counter()
        reconstruct(cells, values, method=method, valid=valid, prior=prior)
        return time.perf_counter() - t0

    timer = timer or time_one
    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, rate=rate, repeats=repeats,
                                   load_average_at_start=" ".join(f"{x:.2f}" for x in os.getloadavg()))
    data = {"bench": NAME, "runs": [header], "config": {"rate": rate, "repeats": repeats, "materials": list(materials),
                                                        "target_ratio": TARGET_RATIO, "aim_seconds": AIM_SECONDS},
            "trials": []}
    for material in materials:
        sample = sample_reference(material_table(material), rate, seed=0) if timed_here else material
        for repeat in range(repeats):
            for method in (METHODS if repeat % 2 == 0 else METHODS[::-1]):
                seconds = timer(method, sample)
                data["trials"].append({"material": material, "method": method, "repeat": repeat + 1,
                                       "seconds": seconds})
                common.log(f"{material} {method} #{repeat + 1}: {seconds:.2f} s")
        _summarise(data)
        files.write(data, render_markdown(data))
    return data


def _summarise(data):
    trials = data["trials"]
    for method in METHODS:
        data[f"{method}_median_s"] = common.median([t["seconds"] for t in trials if t["method"] == method])
    data["per_material"] = {}
    for material in dict.fromkeys(t["material"] for t in trials):
        data["per_material"][material] = {method: common.median([t["seconds"] for t in trials if
                                                                 t["material"] == material and t["method"] == method])
                                          for method in METHODS}
    fast, prior = data["fast_median_s"], data["prior_median_s"]
    data["ratio"] = prior / fast if fast and prior else None
    data["target_passed"] = None if data["ratio"] is None else data["ratio"] <= TARGET_RATIO


def render_markdown(data) -> str:
    config = data["config"]
    rows = [(material, fmt(m["fast"], ".2f"), fmt(m["prior"], ".2f"),
             fmt(m["prior"] / m["fast"] if m["fast"] and m["prior"] else None, ".3f"))
            for material, m in data["per_material"].items()]
    ratio = data.get("ratio")
    verdict = common.verdict(data.get("target_passed"), None if ratio is None else f"{ratio:.3f}x")
    return "\n".join([
        "# The combined method's time against fast's (alternating runs)",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"Each material's {config['rate']:.0%} sample (seed 0) reconstructed {config['repeats']} times by `fast` and "
        "by the combined method (`prior`, with the default prior, trained without these six materials), "
        "alternating which goes first, one reconstruction at a time in one process. Seconds: the `reconstruct` "
        "call (the log of the samples, the solve, the table); the prior is loaded once, before.",
        "",
        markdown_table(["material", "fast s (median)", "prior s (median)", "prior / fast"], rows),
        "",
        f"Medians over every run: fast {fmt(data.get('fast_median_s'), '.2f')} s, prior "
        f"{fmt(data.get('prior_median_s'), '.2f')} s.",
        "",
        f"Target 13 (e): the combined method no slower than fast (medians): {verdict}. The aim of under "
        f"{AIM_SECONDS:g} s on 2 cores: {'met' if (data.get('prior_median_s') or 1e9) < AIM_SECONDS else 'not met'}.",
    ])
