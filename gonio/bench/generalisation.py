"""``gonio bench generalisation``: ``fast`` on every material of the MERL, RGL and Nielsen sets.

The six seed materials are what the method was developed on; this bench
checks it holds everywhere else, with the same settings (nothing is tuned
per material).  Each material's table is written into the cache (never
into the repository) from the shipped fits if it is not there yet, sampled
at the rate with seed 0, reconstructed with ``fast`` and scored.

Results go to ``generalisation.json`` / ``generalisation.md``, rewritten
after every material; ``resume=True`` keeps what is already recorded.
"""

from __future__ import annotations

from pathlib import Path

from ..reconstruction.merl import read_merl
from ..reconstruction.sampling import percent
from ..reconstruction.trial import run_trial
from . import common
from .common import fmt, markdown_table, median

NAME = "generalisation"
METHOD = "fast"
SEED = 0
DEFAULT_RATE = 0.05
#: Metric 1 below this counts as a poor reconstruction in the summary.
POOR_DB = 40.0
WORST = 5


def _key(record):
    return (record["db"], record["material"])


def run(*, dbs=common.DATABASES, rate=DEFAULT_RATE, cache=None, limit=None, out=common.DEFAULT_OUT,
        command="gonio bench generalisation", resume=False, trial=None) -> dict:
    """Run ``fast`` on every material of each database and write the report.

    Parameters
    ----------
    dbs : sequence of {"merl", "rgl", "nielsen"}
    rate : float
        Sampling rate of every trial (seed 0).
    cache : path, optional
        Root of the table cache; a database's tables are in ``cache/<db>``.
        Default :func:`common.cache_root` (``~/.cache/gonio/tables``).
    limit : int, optional
        Only the first ``limit`` materials of each database (in
        ``gonio materials`` order), for a quick look.
    out, command, resume
        As for :func:`gonio.bench.paper_table.run`.
    trial : callable
        ``trial(reference, rate, seed=, method=, progress=)``; default
        :func:`run_trial`.
    """
    dbs = list(dict.fromkeys(dbs))
    trial = run_trial if trial is None else trial
    for db in dbs:
        if db not in common.DATABASES:
            raise common.BenchError(f"database {db!r} is unknown; choose from {', '.join(common.DATABASES)}")
    if limit is not None and limit < 1:
        raise common.BenchError(f"--limit {limit}: need at least 1 material")
    cache = Path(cache).expanduser() if cache is not None else common.cache_root()
    materials = {db: common.list_materials(db)[:limit] for db in dbs}

    files = common.ResultFiles(out, NAME)
    header = common.machine_header(command, rate=percent(rate), method=METHOD, seed=SEED)
    data = {
        "bench": "generalisation",
        "runs": [header],
        "config": {"dbs": dbs, "rate": rate, "seed": SEED, "method": METHOD, "limit": limit,
                   "materials": materials, "cache": str(cache)},
        "trials": [],
    }
    wanted = {(db, name) for db in dbs for name in materials[db]}
    if resume and (old := files.load()) is not None:
        if old.get("config", {}).get("rate") == rate:
            data["runs"] = list(old.get("runs", [])) + [header]
            data["trials"] = [common.restore_trial(t) for t in old.get("trials", []) if _key(t) in wanted]
    done = {_key(t) for t in data["trials"]}
    todo = [(db, name) for db in dbs for name in materials[db] if (db, name) not in done]

    def save():
        data["summary"] = summarise(data)
        files.write(data, render_markdown(data))

    save()
    with common.progress_bar(total=len(todo), desc="generalisation", unit="material") as bar:
        for db, name in todo:
            bar.set_postfix_str(f"{db}/{name}")
            reference = read_merl(common.table_path(name, cache / db, db=db))
            with common.fraction_bar(name, position=1) as progress:
                record, _ = trial(reference, rate, seed=SEED, method=METHOD, progress=progress)
            record = dict(record, db=db, material=name)
            data["trials"].append(record)
            save()
            common.log(f"{db}/{name}: metric 1 {fmt(record['render_psnr'])} dB, {record['seconds']:.1f} s")
            bar.update()
    return data


def summarise(data) -> dict:
    """Per database: ``materials``, ``expected``, min / median / max Metric 1, the worst, ``under_40``, seconds."""
    out = {}
    for db in data["config"]["dbs"]:
        trials = [t for t in data["trials"] if t["db"] == db]
        m1 = [t["render_psnr"] for t in trials]
        seconds = [t["seconds"] for t in trials]
        out[db] = {
            "materials": len(trials),
            "expected": len(data["config"]["materials"].get(db, [])),
            "render_psnr_min": min(m1) if m1 else None,
            "render_psnr_median": median(m1),
            "render_psnr_max": max(m1) if m1 else None,
            "paper_psnr_median": median(t["paper_psnr"] for t in trials),
            "log_rmse_median": median(t["log_rmse"] for t in trials),
            f"under_{POOR_DB:g}_db": sum(1 for x in m1 if x < POOR_DB),
            "seconds_median": median(seconds),
            "seconds_max": max(seconds) if seconds else None,
            "worst": [t["material"] for t in sorted(trials, key=lambda t: t["render_psnr"])[:WORST]],
        }
    return out


def render_markdown(data) -> str:
    """The report of :func:`run`'s data (partial data gives a partial report)."""
    config = data["config"]
    summary = summarise(data)
    by_key = {_key(t): t for t in data["trials"]}
    out = [
        "# Generalisation: `fast` on every material",
        "",
        common.header_markdown(data["runs"][-1], data["runs"]),
        "",
        f"Every material at {percent(config['rate'])} (seed {config['seed']}, method `{config['method']}`, "
        "the same settings everywhere); tables of the shipped fits (`gonio materials`) in "
        f"`{config['cache']}/<db>`" + (f"; first {config['limit']} materials of each database only"
                                       if config.get("limit") else "") + ".",
    ]
    expected = sum(s["expected"] for s in summary.values())
    if len(data["trials"]) < expected:
        out += ["", f"**Partial results**: {len(data['trials'])} of {expected} materials measured so far."]

    rows = [[db, f"{s['materials']} / {s['expected']}", fmt(s["render_psnr_min"]), fmt(s["render_psnr_median"]),
             fmt(s["render_psnr_max"]), s[f"under_{POOR_DB:g}_db"], fmt(s["paper_psnr_median"]),
             fmt(s["log_rmse_median"], ".4f"), fmt(s["seconds_median"]), fmt(s["seconds_max"])]
            for db, s in summary.items()]
    out += ["", "## Summary", "",
            markdown_table(["database", "materials", "Metric 1 min (dB)", "median", "max",
                            f"under {POOR_DB:g} dB", "Metric 2 median (dB)", "Metric 3 median",
                            "seconds / material (median)", "max s"], rows)]

    rows = []
    for db, s in summary.items():
        for name in s["worst"]:
            t = by_key[(db, name)]
            rows.append([db, name, fmt(t["render_psnr"]), fmt(t["paper_psnr"]), fmt(t["log_rmse"], ".4f")])
    out += ["", f"## The {WORST} worst materials of each database (by Metric 1)", "",
            markdown_table(["database", "material", "Metric 1 (dB)", "Metric 2 (dB)", "Metric 3"], rows, left=2)]

    for db in config["dbs"]:
        rows = [[name, fmt(t["render_psnr"]), fmt(t["paper_psnr"]), fmt(t["log_rmse"], ".4f"), fmt(t["seconds"])]
                for name in config["materials"].get(db, []) if (t := by_key.get((db, name)))]
        out += ["", f"## All materials: {db}", "",
                markdown_table(["material", "Metric 1 (dB)", "Metric 2 (dB)", "Metric 3", "seconds"], rows)]
    return "\n".join(out)
