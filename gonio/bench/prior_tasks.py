"""What the workers of ``gonio bench prior`` run: train a fold's prior, design optimal cells, run one trial.

Each function here is a task :mod:`.prior_study` submits to a
``dask.distributed`` cluster; everything it takes and returns is small and
picklable (names, paths, a budget spelling), and the big things (tables,
priors, the rig's reach) are loaded on the worker itself and kept there:

- :class:`TableLoader` reads a material's table from its database's folder
  (``builtin`` names the analytic materials of
  :mod:`gonio.reconstruction.materials`, which need no folder);
- :func:`train_task` trains (or finds already trained) the prior of a list
  of materials, saved under a cache folder by a hash of what it is trained
  on (:func:`prior_hash`);
- :func:`optimal_task` designs the optimal cells of a budget from a prior;
- :func:`trial_task` samples, reconstructs and scores one material, with
  the prior loaded once per worker process
  (:func:`gonio.reconstruction.prior_store.load_cached`).

Each task first caps the reconstruction's threads (``GONIO_THREADS``, and
BLAS through threadpoolctl) to the ``threads`` it is given, so a worker
process per core does not oversubscribe the machine.
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path

import numpy as np

from ..reconstruction.parallel import THREADS_VAR
from ..reconstruction.prior import train_prior
from ..reconstruction.prior_store import load_cached
from . import common

#: The pseudo-database of the analytic built-in materials (tests, quick looks).
BUILTIN_DB = "builtin"
#: The prior's mapping the study trains with.
MAPPING = "log"


class TableLoader:
    """``loader(db, name) -> table``: a material's ``(90, 90, 180, 3)`` table.

    Parameters
    ----------
    folders : dict
        ``{db: folder}``: where tables of each database may be
        (``NAME.binary``); a material without a file there is evaluated
        from its shipped fit (:func:`gonio.reconstruction.measured.evaluate`,
        about a second, nothing written: a sweep reads a hundred tables).
        The ``builtin`` database needs none.
    """

    def __init__(self, folders):
        self.folders = {db: str(Path(folder).expanduser()) for db, folder in folders.items()}

    def __call__(self, db, name):
        if db == BUILTIN_DB:
            from ..reconstruction.materials import builtin_table

            return builtin_table(name)
        if db not in self.folders:
            raise common.BenchError(f"no table folder for database {db!r}")
        path = Path(self.folders[db]) / f"{name}.binary"
        if path.is_file():
            return common.load_table(name, path.parent, db=db)
        from ..reconstruction import measured

        return measured.evaluate(db, name)


def qualified(db, name) -> str:
    """``merl/alum-bronze``: how a prior records what it was trained on."""
    return f"{db}/{name}"


def prior_hash(materials, components, mapping=MAPPING) -> str:
    """A short hash of a prior's training set (order free), its size and its mapping."""
    text = "\n".join(sorted(qualified(db, name) for db, name in materials))
    text += f"\ncomponents={int(components)}\nmapping={mapping}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def limit_threads(threads) -> None:
    """Cap this process's reconstruction threads: ``fast``'s transforms and passes, and BLAS."""
    threads = max(1, int(threads))
    os.environ[THREADS_VAR] = str(threads)
    _blas_limit(threads)


@functools.lru_cache(maxsize=4)
def _blas_limit(threads):
    from threadpoolctl import threadpool_limits

    # Kept alive for the process's lifetime (the cache holds it), not undone.
    return threadpool_limits(threads)


# --------------------------------------------------------------------------- priors


def train_task(materials, components, cache, loader, threads=1) -> str:
    """Path of the prior trained on ``materials`` (``(db, name)`` pairs), trained now unless cached.

    The prior goes to ``cache/<prior_hash>.npz``; its scratch file (about
    13 MB per material) to the same folder, which is on disk rather than in
    a memory-backed temporary folder.
    """
    limit_threads(threads)
    materials = [tuple(m) for m in materials]
    cache = Path(cache).expanduser()
    path = cache / f"{prior_hash(materials, components)}.npz"
    if path.is_file():
        return str(path)
    cache.mkdir(parents=True, exist_ok=True)
    tables = (loader(db, name) for db, name in materials)
    prior = train_prior(tables, [qualified(db, name) for db, name in materials], components=components,
                        mapping=MAPPING, scratch=cache)
    prior.save(path)
    return str(path)


@functools.lru_cache(maxsize=1)
def reachable_mask():
    """The reference rig's reachable cells (computed once per worker process)."""
    from ..devices.rig_model import RigModel

    mask = RigModel.default().reachable_mask()
    mask.setflags(write=False)
    return mask


def optimal_task(prior_path, count, reach, threads=1):
    """The flat cells of the optimal design of ``count`` cells from a prior (restricted to the rig's reach)."""
    from ..reconstruction.optimal import optimal_cells

    limit_threads(threads)
    allowed = reachable_mask() if reach == "reachable" else None
    cells = optimal_cells(load_cached(prior_path), int(count), allowed=allowed)
    return np.asarray(cells, dtype=np.int64).reshape(-1)


# --------------------------------------------------------------------------- trials


def _random_cells(valid, count, seed, allowed=None):
    """``count`` distinct valid cells (inside ``allowed``) drawn by ``default_rng([seed, count])``."""
    pool = valid.ravel() if allowed is None else valid.ravel() & allowed.ravel()
    pool = np.flatnonzero(pool)
    if pool.size < count:
        raise common.BenchError(f"{count} random cells asked, but only {pool.size} cells can be measured")
    rng = np.random.default_rng([int(seed), int(count)])
    return np.sort(rng.choice(pool, size=int(count), replace=False))


def trial_task(spec, loader, prior_path=None, cells=None, threads=1) -> dict:
    """One trial: the record of :func:`~gonio.reconstruction.trial.run_trial` plus the spec's fields.

    Parameters
    ----------
    spec : dict
        ``fold``, ``db``, ``material``, ``budget`` (its spelling: ``"0.01"``,
        ``"r20"``, ``"20"``), ``kind`` (``rate``, ``random`` or
        ``optimal``), ``value`` (the rate or the count), ``reach`` (``all``
        or ``reachable``), ``method``, ``seed`` and ``prior`` (the hash).
    loader : callable
        ``loader(db, name) -> table``.
    prior_path : str, optional
        The fold's prior (needed by ``pca`` and ``prior``).
    cells : int array, optional
        The optimal design, for an ``optimal`` budget.
    threads : int
        Reconstruction threads of this task.

    A ``rate`` budget with ``reachable`` draws at the rate over every valid
    cell and measures the reachable ones only (what a rig measuring that
    plan gets); ``random`` and ``optimal`` budgets pick their cells inside
    the reach, so all of them are measured.
    """
    from ..reconstruction.geometry import valid_mask
    from ..reconstruction.trial import run_trial

    limit_threads(threads)
    reference = loader(spec["db"], spec["material"])
    reach = reachable_mask() if spec["reach"] == "reachable" else None
    options = {}
    if spec["method"] != "fast":
        options["prior"] = load_cached(prior_path)
    kind = spec["kind"]
    if kind == "rate":
        record, _ = run_trial(reference, spec["value"], seed=spec["seed"], method=spec["method"],
                              measurable=reach, **options)
    else:
        valid = valid_mask(reference)
        if kind == "random":
            chosen = _random_cells(valid, spec["value"], spec["seed"], reach)
        else:
            chosen = np.asarray(cells, dtype=np.int64)
            chosen = chosen[valid.ravel()[chosen]]  # a design's cell this table leaves unmeasured is dropped
        record, _ = run_trial(reference, None, seed=spec["seed"], method=spec["method"], cells=chosen, **options)
    record = dict(record)
    record.update({key: spec[key] for key in ("fold", "db", "material", "budget", "reach", "method", "seed",
                                              "prior")})
    record["worker_threads"] = int(threads)
    return record
