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

By default the same is timed a second time on the sample's cells the
reference rig can reach (``reachable``), where the prior fills the blind
fifth of the table and so has the most work to do; the target's verdict is
on the sample over all cells, the reachable figure is reported beside it.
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
#: The samples timed: every cell of the draw, and the cells of it the reference rig reaches.
REACHES = ("all", "reachable")
#: What the combined method may take against fast (medians): no slower.
TARGET_RATIO = 1.0
#: What the issue aims at beside the target (seconds, median of the combined method).
AIM_SECONDS = 1.0


def run(*, materials=common.SEED_MATERIALS, rate=DEFAULT_RATE, repeats=DEFAULT_REPEATS, reaches=REACHES,
        out=common.DEFAULT_OUT, command="gonio bench prior-speed", timer=None) -> dict:
    """Time both methods ``repeats`` times per material and reach, alternating; write ``prior_speed.json`` / ``.md``.

    ``timer(method, sample)`` times one reconstruction (a test passes its
    own, which gets ``(material, reach)`` as its sample).
    """
    from ..reconstruction.materials import material_table
    from ..reconstruction.prior_store import default_prior
    from ..reconstruction.reconstruct import reconstruct
    from ..reconstruction.trial import sample_reference

    if repeats < 1:
        raise common.BenchError(f"--repeats {repeats}: need at least 1")
    unknown = [r for r in reaches if r not in REACHES]
    if unknown or not reaches:
        raise common.BenchError(f"--reach {' '.join(unknown)}: choose from {', '.join(REACHES)}")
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
                                                        "reaches": list(reaches), "target_ratio": TARGET_RATIO,
                                                        "aim_seconds": AIM_SECONDS},
            "trials": []}
    for material in materials:
        drawn = sample_reference(material_table(material), rate, seed=0) if timed_here else None
        for reach in reaches:
            sample = _reached(drawn, reach) if timed_here else (material, reach)
            for repeat in range(repeats):
                for method in (METHODS if repeat % 2 == 0 else METHODS[::-1]):
                    seconds = timer(method, sample)
                    data["trials"].append({"material": material, "reach": reach, "method": method,
                                           "repeat": repeat + 1, "seconds": seconds})
                    common.log(f"{material} ({reach}) {method} #{repeat + 1}: {seconds:.2f} s")
            _summarise(data)
            files.write(data, render_markdown(data))
    return data


def _reached(sample, reach):
    """The drawn sample, or (``reachable``) its cells the reference rig can reach."""
    if reach == "all":
        return sample
    from ..devices.rig_model import RigModel

    valid, cells, values = sample
    keep = RigModel.default().reachable_mask().reshape(-1)[cells]
    return valid, cells[keep], values[keep]


def _summarise(data):
    """Medians per reach (``data["reaches"]``) and per material and reach; the verdict on the first reach timed."""
    trials = data["trials"]

    def median(method, **where):
        return common.median([t["seconds"] for t in trials if t["method"] == method
                              and all(t.get(key, "all") == value for key, value in where.items())])

    def ratio(fast, prior):
        return prior / fast if fast and prior else None

    data["reaches"] = {}
    for reach in dict.fromkeys(t.get("reach", "all") for t in trials):
        medians = {method: median(method, reach=reach) for method in METHODS}
        data["reaches"][reach] = {**medians, "ratio": ratio(medians["fast"], medians["prior"])}
    data["per_material"] = [{"material": material, "reach": reach,
                             **{method: median(method, material=material, reach=reach) for method in METHODS}}
                            for material, reach in dict.fromkeys((t["material"], t.get("reach", "all"))
                                                                 for t in trials)]
    judged = data["reaches"][data["config"]["reaches"][0]]
    data["judged_reach"] = data["config"]["reaches"][0]
    data["fast_median_s"], data["prior_median_s"], data["ratio"] = judged["fast"], judged["prior"], judged["ratio"]
    data["target_passed"] = None if data["ratio"] is None else data["ratio"] <= TARGET_RATIO


def render_markdown(data) -> str:
    config = data["config"]
    rows = [(m["material"], m["reach"], fmt(m["fast"], ".2f"), fmt(m["prior"], ".2f"),
             fmt(m["prior"] / m["fast"] if m["fast"] and m["prior"] else None, ".3f"))
            for m in data["per_material"]]
    medians = [(reach, fmt(m["fast"], ".2f"), fmt(m["prior"], ".2f"), fmt(m["ratio"], ".3f"))
               for reach, m in data["reaches"].items()]
    ratio = data.get("ratio")
    verdict = common.verdict(data.get("target_passed"), None if ratio is None else f"{ratio:.3f}x")
    judged = data["judged_reach"]
    return "\n".join([
        "# The combined method's time against fast's (alternating runs)",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"Each material's {config['rate']:.0%} sample (seed 0) reconstructed {config['repeats']} times by `fast` and "
        "by the combined method (`prior`, with the default prior, trained without these six materials), "
        "alternating which goes first, one reconstruction at a time in one process; `all`: every cell of the "
        "draw, `reachable`: the cells of it the reference rig can reach (the prior then fills the table's blind "
        "fifth). Seconds: the `reconstruct` call (the log of the samples, the solve, the table); the prior is "
        "loaded once, before.",
        "",
        markdown_table(["material", "reach", "fast s (median)", "prior s (median)", "prior / fast"], rows),
        "",
        "Medians over every run of a reach:",
        "",
        markdown_table(["reach", "fast s", "prior s", "prior / fast"], medians),
        "",
        f"Target 13 (e): the combined method no slower than fast (medians, the {judged} sample): {verdict}. "
        f"The aim of under {AIM_SECONDS:g} s on 2 cores: "
        f"{'met' if (data.get('prior_median_s') or 1e9) < AIM_SECONDS else 'not met'}.",
    ])
