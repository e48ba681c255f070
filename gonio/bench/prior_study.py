"""``gonio bench prior``: the held-out study of the learned prior, its trials run on ``dask.distributed``.

The 100 MERL fits are split into ``K`` folds (a fixed permutation of the
sorted names, so every run splits alike); each fold's materials are scored
with a prior trained on the other folds' materials only, and the RGL and
Nielsen materials with a prior trained on all the MERL ones.  Every
(material, budget, reach, method, seed) is one trial: budgets are a rate
(``0.01``: that share of the valid cells, drawn at random), ``rN`` (``N``
random cells) or ``N`` (the ``N`` optimal cells of the fold's prior); reach
is ``all`` (every valid cell may be measured) or ``reachable`` (only what the
reference rig reaches); methods ``fast``, ``pca`` and ``prior``.

Each prior, each optimal design and each trial is a task on a dask cluster:
by default a local cluster of one single-threaded worker process per usable
CPU (``workers=``), or an existing cluster (``scheduler="tcp://host:8786"``).
Results are written as they complete, so an interrupted sweep leaves a valid
partial report, and ``resume=True`` skips every trial already recorded (the
key: fold, database, material, budget, reach, method, seed and the hash of
the fold's prior, none for ``fast`` on random cells); recorded trials outside the configuration resumed are
kept aside in the JSON (``set_aside``), out of the report, for a later run
that asks for them again.  Priors are cached under ``prior_cache``
(``~/.cache/gonio/bench-priors/<hash>.npz``) and reused by later runs.

Running on a cluster::

    dask scheduler                                   # on one machine
    dask worker tcp://HOST:8786 --nworkers 8 --nthreads 1   # on each worker machine
    gonio bench prior --scheduler tcp://HOST:8786 --resume

Every worker needs the same gonio, and the table folders (``--merl-dir``,
``--cache``) and ``--prior-cache`` at the same paths (a shared file system),
since tasks pass paths, not tables.  ``--threads`` sets each task's solver
threads (1 suits one worker process per core).  A small sweep for a first
look: ``gonio bench prior --folds 5 --fold-materials 2 --test-materials 2``.
The report (targets and tables) is :mod:`.prior_report`.
"""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from ..reconstruction.sampling import percent
from . import common
from . import prior_report as report
from . import prior_tasks as tasks

NAME = "prior"
METHODS = ("fast", "pca", "prior")
PRIOR_METHODS = ("pca", "prior")
REACHES = ("all", "reachable")
DEFAULT_BUDGETS = ("20", "100", "r20", "0.001", "0.01", "0.05")
DEFAULT_FOLDS = 5
DEFAULT_COMPONENTS = 64
DEFAULT_TEST_DBS = ("rgl", "nielsen")
#: Seed of the permutation that splits the materials into folds.
SPLIT_SEED = 13
#: The most cells a count budget takes (a thousandth of a table is 1,111; a design beyond this is not tiny).
MAX_COUNT = 100_000
MAX_FOLDS = 100
MAX_COMPONENTS = 1024
DEFAULT_PRIOR_CACHE = Path("~/.cache/gonio/bench-priors")
#: Seconds between two rewrites of the result files while trials complete.
SAVE_INTERVAL_S = 2.0


class StudyError(common.BenchError):
    """The study cannot run as asked (a bad budget, method, reach, fold count...)."""


# --------------------------------------------------------------------------- options


def parse_budget(text) -> tuple[str, str, float]:
    """``(spelling, kind, value)`` of a budget: ``"0.01"`` or ``"1%"`` a rate, ``"r20"`` random, ``"20"`` optimal."""
    t = str(text).strip().lower()
    accepted = "give a rate in (0, 1] (0.01 or 1%), rN for N random cells, or N for N optimal cells"
    try:
        if t.startswith("r") and t[1:].isdigit():
            kind, value = "random", int(t[1:])
        elif t.isdigit():
            kind, value = "optimal", int(t)
        elif t.endswith("%"):
            kind, value = "rate", float(t[:-1]) / 100
        else:
            kind, value = "rate", float(t)
    except ValueError:
        raise StudyError(f"budget {str(text)[:40]!r} is not understood; {accepted}") from None
    if kind == "rate":
        if not (math.isfinite(value) and 0 < value <= 1):
            raise StudyError(f"budget {str(text)[:40]!r} is not a rate in (0, 1]; {accepted}")
        return f"{value:g}", kind, value
    if not 1 <= value <= MAX_COUNT:
        raise StudyError(f"budget {str(text)[:40]!r}: a count of cells must be in 1..{MAX_COUNT:,}; {accepted}")
    return (f"r{value}" if kind == "random" else str(value)), kind, value


def _choices(values, allowed, what):
    values = list(dict.fromkeys(str(v).strip() for v in values))
    for v in values:
        if v not in allowed:
            raise StudyError(f"{what} {v[:40]!r} is unknown; choose from {', '.join(allowed)}")
    if not values:
        raise StudyError(f"no {what} given; choose from {', '.join(allowed)}")
    return values


def split_folds(names, folds) -> list[list[str]]:
    """``folds`` lists of names: a fixed permutation of the sorted names, dealt round robin."""
    names = sorted(set(names))
    if not 2 <= folds <= len(names):
        raise StudyError(f"--folds {folds}: need 2 to {len(names)} folds for {len(names)} materials")
    order = np.random.default_rng(SPLIT_SEED).permutation(len(names))
    return [[names[i] for i in order[f::folds]] for f in range(folds)]


# --------------------------------------------------------------------------- the plan


def _key(t):
    return (str(t["fold"]), t["db"], t["material"], t["budget"], t["reach"], t["method"], int(t["seed"]),
            t["prior"])


def plan(*, pool, test, folds, budgets, methods, reaches, components, seeds, fold_materials=None,
         tested=None) -> dict:
    """What the study runs: the priors (training sets), the designs and the trial specs.

    ``pool`` is the list of ``(db, name)`` the folds split; ``test`` maps a
    test database to its names.  Optimal budgets are run with seed 0 only
    (their cells do not depend on a seed).
    """
    by_name = dict((name, db) for db, name in pool)
    if len(by_name) != len(pool):
        raise StudyError("a material appears twice in the fold pool")
    split = split_folds(by_name, folds)
    priors, groups = {}, []
    needs_prior = any(m in PRIOR_METHODS for m in methods) or any(b[1] == "optimal" for b in budgets)
    for f, names in enumerate(split):
        train = [(by_name[n], n) for n in sorted(by_name) if n not in set(names)]
        if needs_prior and len(train) < 2:
            raise StudyError(f"fold {f} leaves {len(train)} material to train on; a prior needs 2: use fewer folds")
        chosen = [n for n in names if tested is None or n in tested][:fold_materials]
        groups.append((f, [(by_name[n], n) for n in chosen], train))
    if test:
        groups.append(("all", [(db, n) for db, names in test.items() for n in names], sorted(pool)))
    specs = []
    for fold, materials, train in groups:
        h = tasks.prior_hash(train, components)
        if needs_prior:
            priors[h] = train
        for db, name in materials:
            for spelling, kind, value in budgets:
                for reach in reaches:
                    for method in methods:
                        for seed in (range(seeds) if kind != "optimal" else (0,)):
                            specs.append({"fold": fold, "db": db, "material": name, "budget": spelling, "kind": kind,
                                          "value": value, "reach": reach, "method": method, "seed": seed,
                                          # fast on random cells does not depend on the prior: no hash, so
                                          # a sweep resumed with other priors keeps those trials
                                          "prior": h if method in PRIOR_METHODS or kind == "optimal" else None})
    return {"split": split, "priors": priors, "specs": specs}


# --------------------------------------------------------------------------- the cluster


def _client(scheduler, workers):
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError, ValueError) as error:
            raise StudyError(f"cannot connect to the dask scheduler {scheduler!r}: {error}") from None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


def _usable_cpus():
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _first_line(error):
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"


def run(*, folds=DEFAULT_FOLDS, budgets=DEFAULT_BUDGETS, methods=METHODS, reaches=REACHES,
        components=DEFAULT_COMPONENTS, seeds=1, test_dbs=DEFAULT_TEST_DBS, fold_materials=None,
        test_materials=None, materials=None, merl_dir=None, cache=None, prior_cache=DEFAULT_PRIOR_CACHE,
        scheduler=None, workers=None, threads=1, out=common.DEFAULT_OUT, command="gonio bench prior",
        resume=False, pool=None, test=None, loader=None) -> dict:
    """Run the study (or what is left of it with ``resume``) and write ``prior.json`` / ``prior.md``.

    Parameters
    ----------
    folds : int
        ``K`` of the k-fold split of the MERL materials (at least 2).
    budgets : sequence of str
        Spellings of :func:`parse_budget`.
    methods, reaches : sequences of str
        From :data:`METHODS` and :data:`REACHES`.
    components : int
        Components of every prior.
    seeds : int
        Seeds ``0 .. seeds - 1`` of the random budgets.
    test_dbs : sequence of str
        Databases scored with the prior of all the MERL materials.
    fold_materials, test_materials : int, optional
        Score only the first N materials of each fold / each test database
        (every prior is still trained on its full training set).
    materials : sequence of str, optional
        Score only these MERL materials (each with its own fold's prior).
    merl_dir, cache : path, optional
        Folder of the MERL tables (default :func:`common.default_merl_dir`)
        and root of the others' (``cache/<db>``, default
        ``~/.cache/gonio/merl``); missing tables are generated there.
    prior_cache : path
        Where trained priors are kept, by hash of their training set.
    scheduler : str, optional
        Address of an existing dask scheduler; default a local cluster of
        ``workers`` processes (default: the usable CPUs).
    threads : int
        Reconstruction threads per task.
    out, command, resume
        As for :func:`gonio.bench.paper_table.run`.
    pool, test, loader : optional
        Replace the materials: ``pool`` the ``(db, name)`` pairs the folds
        split (instead of every MERL material), ``test`` ``{db: [names]}``
        (instead of the test databases'), ``loader(db, name) -> table`` a
        picklable table loader (default :class:`.prior_tasks.TableLoader`); ``builtin``
        names the built-in materials.
    """
    budgets = [parse_budget(b) for b in dict.fromkeys(budgets)]
    if not budgets:
        raise StudyError("no budget given; give a rate (0.01), rN (r20) or N (20)")
    methods = _choices(methods, METHODS, "method")
    reaches = _choices(reaches, REACHES, "reach")
    if not 1 <= int(components) <= MAX_COMPONENTS:
        raise StudyError(f"--components {components}: give 1..{MAX_COMPONENTS}")
    if not 1 <= int(seeds) <= 1000:
        raise StudyError(f"--seeds {seeds}: give 1..1000")
    if not 2 <= int(folds) <= MAX_FOLDS:
        raise StudyError(f"--folds {folds}: give 2..{MAX_FOLDS} (each fold is scored with the others' prior)")
    if workers is not None and not 1 <= int(workers) <= 1024:
        raise StudyError(f"--workers {workers}: give 1..1024")
    if not 1 <= int(threads) <= 256:
        raise StudyError(f"--threads {threads}: give 1..256")
    for name, value in (("--fold-materials", fold_materials), ("--test-materials", test_materials)):
        if value is not None and value < 1:
            raise StudyError(f"{name} {value}: give at least 1")
    test_dbs = list(dict.fromkeys(test_dbs))
    for db in test_dbs:
        if db not in ("rgl", "nielsen"):
            raise StudyError(f"test database {db!r} is unknown; choose from rgl, nielsen")
    merl_dir = Path(merl_dir).expanduser() if merl_dir else common.default_merl_dir()
    cache = Path(cache).expanduser() if cache else common.cache_root()
    if pool is None:
        pool = [("merl", n) for n in common.list_materials("merl")]
    pool = [tuple(p) for p in pool]
    if materials is not None:
        unknown = sorted(set(materials) - {n for _, n in pool})
        if unknown:
            raise StudyError(f"material {unknown[0][:40]!r} is not in the fold pool; choose from "
                             + ", ".join(sorted(n for _, n in pool)[:8]) + ", ...")
    if test is None:
        test = {db: common.list_materials(db) for db in test_dbs}
    test_counts = {db: len(names) for db, names in test.items()}
    test = {db: list(names)[:test_materials] for db, names in test.items()}
    if loader is None:
        loader = tasks.TableLoader({"merl": merl_dir, **{db: cache / db for db in ("rgl", "nielsen")}})
    prior_cache = Path(prior_cache).expanduser()

    the_plan = plan(pool=pool, test=test, folds=int(folds), budgets=budgets, methods=methods, reaches=reaches,
                    components=int(components), seeds=int(seeds), fold_materials=fold_materials,
                    tested=None if materials is None else set(materials))
    specs = the_plan["specs"]
    config = {"folds": int(folds), "split": the_plan["split"], "pool": [list(p) for p in pool],
              "test": test, "test_counts": test_counts, "budgets": [b[0] for b in budgets], "methods": methods,
              "reaches": reaches,
              "components": int(components), "seeds": int(seeds), "fold_materials": fold_materials,
              "test_materials": test_materials, "materials": None if materials is None else list(materials),
              "priors": {h: [f"{db}/{n}" for db, n in train] for h, train in the_plan["priors"].items()},
              "prior_cache": str(prior_cache)}
    scored = sorted({s["material"] for s in specs if s["fold"] != "all"})
    header = common.machine_header(
        command, folds=int(folds), scored=f"{len(scored)} of {len(pool)} MERL materials in the folds"
        + "".join(f", {len(n)} {db}" for db, n in test.items()),
        cluster=scheduler or f"local, {workers or _usable_cpus()} worker processes", threads_per_task=int(threads))
    files = common.ResultFiles(out, NAME)
    data = {"bench": "prior", "runs": [header], "config": config, "trials": [], "set_aside": [], "failures": []}
    wanted = {_key(s) for s in specs}
    if resume and (old := files.load()) is not None:
        data["runs"] = list(old.get("runs", [])) + [header]
        recorded = [common.restore_trial(t) for t in old.get("trials", []) + old.get("set_aside", [])]
        data["trials"] = [t for t in recorded if _key(t) in wanted]
        # Trials of another configuration are kept, out of the report, for a later run that wants them.
        data["set_aside"] = [t for t in recorded if _key(t) not in wanted]
    done = {_key(t) for t in data["trials"]}
    todo = [s for s in specs if _key(s) not in done]
    header["trials_planned"] = header["trials_run"] = 0
    header["priors_trained"] = 0

    def save():
        data["targets"] = report.check_targets(data)
        files.write(data, report.render_markdown(data))

    save()
    if not todo:
        return data
    client, cluster = _client(scheduler, int(workers or _usable_cpus()))
    try:
        _sweep(client, the_plan, todo, data, header, loader, prior_cache, int(components), int(threads), save)
    finally:
        save()  # every trial completed so far, also when interrupted
        client.close()
        if cluster is not None:
            cluster.close()
    if data["failures"]:
        first = data["failures"][0]
        raise StudyError(f"{len(data['failures'])} of {len(todo)} trials failed (kept out of {files.json}; "
                         f"--resume runs them again); first: {first['trial']}: {first['error']}")
    return data


def _needs_prior(spec):
    return spec["prior"] is not None


def _sweep(client, the_plan, todo, data, header, loader, prior_cache, components, threads, save):
    from distributed import as_completed

    priors, designs, futures = {}, {}, {}

    def prior_of(h):
        if h not in priors:
            path = prior_cache / f"{h}.npz"
            if path.is_file():
                priors[h] = str(path)
            else:
                priors[h] = client.submit(tasks.train_task, the_plan["priors"][h], components, str(prior_cache), loader,
                                          threads, key=f"train-{h}", pure=False)
                header["priors_trained"] += 1
        return priors[h]

    for spec in todo:
        prior = prior_of(spec["prior"]) if _needs_prior(spec) else None
        cells = None
        if spec["kind"] == "optimal":
            design = (spec["prior"], spec["value"], spec["reach"])
            if design not in designs:
                designs[design] = client.submit(tasks.optimal_task, prior, spec["value"], spec["reach"], threads,
                                                key=f"optimal-{spec['prior']}-{spec['value']}-{spec['reach']}",
                                                pure=False)
            cells = designs[design]
        future = client.submit(tasks.trial_task, spec, loader, prior, cells, threads, pure=False,
                               key="trial-" + "-".join(str(k) for k in _key(spec)))
        futures[future] = spec
    header["trials_planned"] = len(futures)  # and trials_run counts those that ended, so a stopped run says so
    common.log(f"prior study: {len(futures)} trials, {header['priors_trained']} priors to train, "
               f"{len(designs)} optimal designs")
    last = time.monotonic()
    with common.progress_bar(total=len(futures), desc="prior", unit="trial") as bar:
        for future in as_completed(list(futures)):
            spec = futures[future]
            header["trials_run"] += 1
            label = (f"fold {spec['fold']} {spec['db']}/{spec['material']} {spec['budget']} {spec['reach']} "
                     f"{spec['method']} seed {spec['seed']}")
            if future.status == "error":
                error = _first_line(future.exception())
                data["failures"].append({"trial": label, "error": error})
                common.log(f"{label}: FAILED {error}")
            else:
                record = future.result()
                data["trials"].append(record)
                common.log(f"{label}: metric 1 {common.fmt(record['render_psnr'])} dB, "
                           f"{record['samples']:,} cells"
                           + (f" ({percent(record['rate'])})" if spec["kind"] == "rate" else "")
                           + f", {record['seconds']:.1f} s")
            future.release()
            bar.update()
            if time.monotonic() - last >= SAVE_INTERVAL_S:
                save()
                last = time.monotonic()
