"""``gonio bench bluesky``: readings per second of a plan through a Bluesky RunEngine vs ``gonio acquire``.

Issue 15, target (c): the RunEngine path must keep at least half of
``gonio acquire``'s rate on the same simulator.  One plan (default 1 %,
seed 0, the reference rig, auto exposure) is measured ``pairs`` times by
each path, alternating which goes first, each on a fresh simulator process
(``gonio sim --speed 0 --no-noise``: moves and exposures take no simulated
time, so what is timed is the software: protocol, driver, engine, store):

- **acquire**: :class:`gonio.acquisition.session.AcquireSession` (what
  ``gonio acquire --device URL --plan PLAN --db FILE`` runs: gonio's run
  engine on :class:`~gonio.devices.serial_rig.SerialRig`, its batched writer,
  the online reconstruction attached), its ``readings_per_s``;
- **bluesky**: a ``bluesky.RunEngine`` running
  :func:`gonio.bluesky.plans.brdf_scan` on the ophyd-async devices of
  :func:`gonio.bluesky.rig_devices.connect_rig` over the same socket protocol,
  documents to :class:`gonio.bluesky.callback.GonioCallback` (the store and
  the online reconstruction), readings per second from the start document to
  the stop document.

Neither reconstructs while measuring (one reconstruction at the end, not
timed).  Both stores must hold every planned reading, once, and the same
readings (counts compared).  The verdict is on the medians.  Results go to
``bluesky.json`` / ``bluesky.md`` with the machine header and the load
average (the machine's load moves both figures).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from . import common
from .common import fmt, markdown_table

NAME = "bluesky"
DEFAULT_RATE = 0.01
DEFAULT_PAIRS = 3
DEFAULT_MATERIAL = "glossy-plastic"
#: The RunEngine path must keep at least this share of gonio acquire's readings per second.
TARGET_RATIO = 0.5
PATHS = ("acquire", "bluesky", "bluesky-fly")
#: The RunEngine paths: brdf_scan (a step scan: a reading per event) and brdf_fly (the rig as a flyer: pages).
RUNENGINE_PATHS = ("bluesky", "bluesky-fly")
#: Readings between two online reconstructions while timing: none (one at the end).
_NO_PREVIEWS = 10**9


def _load():
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _counts(store, run_id):
    import numpy as np

    arrays = store.reading_arrays(run_id)
    order = np.argsort(arrays["entries"])
    return arrays["entries"][order], arrays["counts"][order]


def time_acquire(plan, material, folder) -> dict:
    """One ``gonio acquire`` run of ``plan`` on a fresh simulator; its figures."""
    from ..acquisition.session import AcquireSession
    from ..acquisition.store import Store
    from ..sim.launch import simulator

    load = _load()
    with simulator(material, "--speed", "0", "--no-noise") as (_, url), Store(Path(folder) / "acquire.sqlite") as store:
        session = AcquireSession(store, url, plan, every=_NO_PREVIEWS)
        result = session.run()
        entries, counts = _counts(store, result.run)
    return {"path": "acquire", "state": result.state, "readings": result.readings, "planned": result.planned,
            "seconds": result.seconds, "readings_per_s": result.readings_per_s, "duplicates": 0,
            "load_average": load, "_entries": entries, "_counts": counts}


def time_bluesky(plan, material, folder, fly=False) -> dict:
    """One RunEngine run of ``brdf_scan(plan)`` (``fly``: ``brdf_fly``) on ``connect_rig`` devices of a fresh
    simulator; its figures."""
    from bluesky import RunEngine
    from bluesky.run_engine import call_in_bluesky_event_loop

    from ..acquisition.store import Store
    from ..bluesky.callback import GonioCallback
    from ..bluesky.plans import brdf_fly, brdf_scan
    from ..bluesky.rig_devices import connect_rig
    from ..sim.launch import simulator

    load = _load()
    RE = RunEngine(context_managers=[])
    path = "bluesky-fly" if fly else "bluesky"
    with simulator(material, "--speed", "0", "--no-noise") as (_, url), \
            Store(Path(folder) / f"{path}.sqlite") as store:
        devices = call_in_bluesky_event_loop(connect_rig(url))
        try:
            callback = GonioCallback(store, every=_NO_PREVIEWS)
            if fly:
                scan = brdf_fly(plan, devices.flyer, lamp=devices.lamp)
            else:
                scan = brdf_scan(plan, devices.axes, devices.detector, lamp=devices.lamp)
            t0 = time.perf_counter()
            RE(scan, callback)
            wall = time.perf_counter() - t0
            result = callback.wait()
            callback.close()
        finally:
            devices.close()
        entries, counts = _counts(store, result.run)
    return {"path": path, "state": result.state, "readings": result.readings, "planned": result.planned,
            "seconds": result.seconds, "readings_per_s": result.readings_per_s, "duplicates": callback.duplicates,
            "runengine_seconds": wall, "load_average": load, "_entries": entries, "_counts": counts}


def time_bluesky_fly(plan, material, folder) -> dict:
    """One RunEngine run of ``brdf_fly(plan)`` on ``connect_rig(url).flyer``; its figures."""
    return time_bluesky(plan, material, folder, fly=True)


TIMERS = {"acquire": time_acquire, "bluesky": time_bluesky, "bluesky-fly": time_bluesky_fly}


def run(*, rate=DEFAULT_RATE, seed=0, pairs=DEFAULT_PAIRS, material=DEFAULT_MATERIAL, out=common.DEFAULT_OUT,
        command="gonio bench bluesky", timers=None) -> dict:
    """Time both paths ``pairs`` times, alternating, and write ``bluesky.json`` / ``bluesky.md``; the data."""
    import numpy as np

    from ..acquisition.engine import favour_run_threads
    from ..acquisition.planner import make_plan
    from ..devices.ophyd_config import require_bluesky

    require_bluesky()
    if pairs < 1:
        raise common.BenchError(f"--pairs {pairs}: need at least 1")
    timers = timers or TIMERS
    favour_run_threads()  # as gonio acquire does
    plan = make_plan(rate, seed=seed)
    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, rate=rate, seed=seed, pairs=pairs, material=material,
                                   load_average_at_start=_load())
    data = {"bench": NAME, "runs": [header],
            "config": {"rate": rate, "seed": seed, "pairs": pairs, "material": material, "entries": len(plan),
                       "target_ratio": TARGET_RATIO, "exposure": plan.exposure or plan.exposure_ms},
            "trials": []}
    reference = None
    for pair in range(pairs):
        order = PATHS if pair % 2 == 0 else PATHS[::-1]  # alternate which goes first
        for path in order:
            with tempfile.TemporaryDirectory(prefix="gonio-bench-bluesky-") as folder:
                trial = timers[path](plan, material, folder)
            entries, counts = trial.pop("_entries"), trial.pop("_counts")
            if reference is None:
                reference = (entries, counts)
            trial["pair"] = pair + 1
            trial["complete"] = (trial["state"] == "completed" and trial["readings"] == len(plan)
                                 and len(set(entries.tolist())) == len(plan))
            trial["same_readings"] = bool(np.array_equal(entries, reference[0])
                                          and np.allclose(counts, reference[1], rtol=1e-12, atol=0))
            data["trials"].append(trial)
            common.log(f"pair {pair + 1} {path}: {trial['readings']:,} readings in {trial['seconds']:.1f} s = "
                       f"{fmt(trial['readings_per_s'], '.0f')}/s (load {trial['load_average']})")
            _summarise(data)
            files.write(data, render_markdown(data))
    return data


def _summarise(data):
    for path in PATHS:
        rates = [t["readings_per_s"] for t in data["trials"] if t["path"] == path and t["readings_per_s"]]
        data[f"{path}_readings_per_s"] = common.median(rates)
    base = data["acquire_readings_per_s"]
    for path in RUNENGINE_PATHS:
        rate = data[f"{path}_readings_per_s"]
        data[f"{path}_ratio"] = rate / base if base and rate else None
    data["all_complete"] = all(t["complete"] and t["same_readings"] for t in data["trials"])
    best = max((data[f"{path}_ratio"] or 0.0) for path in RUNENGINE_PATHS)
    data["ratio"] = best or None
    data["target_passed"] = None if data["ratio"] is None else (data["ratio"] >= TARGET_RATIO and data["all_complete"])


def render_markdown(data) -> str:
    config = data["config"]
    rows = [(t["pair"], t["path"], t["state"], f"{t['readings']:,}", fmt(t["seconds"], ".1f"),
             fmt(t["readings_per_s"], ".0f"), t["duplicates"], "yes" if t["same_readings"] else "NO",
             t["load_average"]) for t in data["trials"]]
    ratio = data.get("ratio")
    verdict = common.verdict(data.get("target_passed"), None if ratio is None else f"{ratio:.1%}")

    def share(path):
        value = data.get(f"{path}_ratio")
        return "n/a" if value is None else f"{value:.1%}"

    return "\n".join([
        "# Readings per second: a Bluesky RunEngine vs gonio acquire",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"One plan ({config['rate']:g} of the valid cells, seed {config['seed']}, {config['entries']:,} reachable "
        f"entries, exposure {config['exposure']}) on `gonio sim --material {config['material']} --speed 0 "
        "--no-noise`, a fresh simulator per trial, measured three ways: `gonio acquire` (gonio's run engine on "
        "SerialRig); a `bluesky.RunEngine` running `gonio.bluesky.plans.brdf_scan` (a step scan, one event per "
        "reading) on `connect_rig`'s ophyd-async devices; and a `RunEngine` running `brdf_fly` (the rig as a "
        "Bluesky flyer measuring 100 entries per chunk, each chunk's readings one EventPage) on "
        "`connect_rig(url).flyer`, all over the same socket protocol, the RunEngine's documents into "
        "`GonioCallback` (gonio's store). The order alternates between pairs. Seconds: from the run's start to "
        "its end (acquire: the engine's session; RunEngine: start to stop document); no reconstruction while "
        "measuring. 'same' compares each trial's stored entries and counts with the first trial's.",
        "",
        markdown_table(["pair", "path", "state", "readings", "seconds", "readings / s", "duplicates", "same",
                        "load average"], rows),
        "",
        f"Medians: acquire {fmt(data.get('acquire_readings_per_s'), '.0f')} readings / s; bluesky step scan "
        f"{fmt(data.get('bluesky_readings_per_s'), '.0f')} readings / s ({share('bluesky')} of acquire); "
        f"bluesky fly scan {fmt(data.get('bluesky-fly_readings_per_s'), '.0f')} readings / s "
        f"({share('bluesky-fly')} of acquire).",
        "",
        f"Target (c): a RunEngine path at least {TARGET_RATIO:.0%} of gonio acquire's rate (medians), every "
        f"trial complete with the same readings: {verdict} (the fly scan {share('bluesky-fly')}, the step scan "
        f"{share('bluesky')}).",
    ])
