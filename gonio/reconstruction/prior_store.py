"""Where priors come from: training one from the shipped materials, and the default prior in the user's cache.

The default prior is trained on first use, on the 94 MERL fits that are
not the six seed materials of the seed paper's table (so every figure on a
seed is held out), and kept in ``$GONIO_CACHE_DIR/priors`` (default
``~/.cache/gonio/priors``): about 300 MB, never inside a repository::

    from gonio.reconstruction.prior_store import default_prior, train_from_databases

    prior = default_prior()                      # trains once (about 2 minutes here), then loads
    prior = train_from_databases(["merl", "rgl"], exclude=["merl/chrome"])

:func:`load_prior` reads a prior given by a user (``None`` or ``"default"``
for the default one).
"""

from __future__ import annotations

import functools
import os
import threading
from pathlib import Path

import numpy as np

from . import measured
from .prior import DEFAULT_COMPONENTS, Prior, PriorError, train_prior

__all__ = ["DEFAULT_EXCLUDED", "choose_method", "default_prior", "default_prior_path", "load_prior",
           "training_names", "train_from_databases"]

#: The seed paper's six materials: the default prior never sees them, so every seed figure is held out.
DEFAULT_EXCLUDED = tuple(f"merl/{name}" for name in (
    "dark-red-paint", "green-fabric", "blue-metallic-paint", "gold-paint", "fruitwood-241", "chrome-steel"))
#: Spelling of the default prior wherever a prior can be named.
DEFAULT_NAME = "default"


def _qualified(text):
    text = str(text)
    if "/" in text:
        return text
    found = measured.resolve(text)
    if found is None:
        raise PriorError(f"unknown material {text!r} to exclude{measured.unknown_hint(text)}; see gonio materials")
    return "/".join(found)


def training_names(databases=("merl",), exclude=()):
    """Qualified names of the shipped materials of ``databases`` minus ``exclude`` (names, bare where unique)."""
    excluded = {_qualified(name) for name in exclude}
    out = []
    for db in databases:
        out.extend(f"{db}/{name}" for name in measured.names(db) if f"{db}/{name}" not in excluded)
    unknown = excluded - {f"{db}/{name}" for db in databases for name in measured.names(db)}
    if unknown:
        raise PriorError(f"excluded materials not in {', '.join(databases)}: {', '.join(sorted(unknown))}")
    return out


def _tables(names, tables_dir=None):
    """The tables of qualified ``names``, one at a time: from ``tables_dir/NAME.binary`` when there, else evaluated."""
    from .merl import read_merl

    for name in names:
        db, bare = name.split("/", 1)
        path = None if tables_dir is None else Path(tables_dir) / f"{bare}.binary"
        yield read_merl(path) if path is not None and path.is_file() else measured.evaluate(db, bare)


def train_from_databases(databases=("merl",), exclude=(), *, components=DEFAULT_COMPONENTS, mapping="log",
                         tables_dir=None, progress=None):
    """A prior trained on the shipped materials of ``databases`` minus ``exclude`` (tables streamed)."""
    names = training_names(databases, exclude)
    k = min(int(components), 3 * len(names) - 1)
    return train_prior(_tables(names, tables_dir), names, components=k, mapping=mapping, progress=progress)


#: Environment variable naming the folder of the default prior (default: the cache's ``priors``).
PRIOR_DIR_VAR = "GONIO_PRIOR_DIR"


def default_prior_path() -> Path:
    """The default prior's file: in ``$GONIO_PRIOR_DIR``, else the cache's ``priors`` (it may not exist yet)."""
    folder = os.environ.get(PRIOR_DIR_VAR)
    folder = Path(folder).expanduser() if folder else measured.cache_dir() / "priors"
    return folder / f"merl-without-seeds-log-{DEFAULT_COMPONENTS}.npz"


def choose_method(method=None, prior=None, announce=None):
    """``(method, Prior or None)`` of what a user asked: the method given, else ``prior`` where a prior is available.

    A prior is available when one is named (``prior``: a path or
    ``"default"``) or the default prior is already built; otherwise the
    default method is ``fast``.  ``pca`` and ``prior`` load the prior
    named, or the default one (training it on first use).
    """
    if method is None:
        method = "prior" if prior is not None or default_prior_path().is_file() else "fast"
    if method in ("pca", "prior"):
        return method, load_prior(prior, announce=announce)
    if prior is not None:
        raise PriorError(f"method {method!r} uses no prior; leave out the prior or choose prior or pca")
    return method, None


def default_prior(progress=None, announce=None) -> Prior:
    """The default prior: loaded from the cache, trained into it first if absent.

    ``announce`` (a callable taking one line) is told before a training
    starts, since it takes minutes.
    """
    path = default_prior_path()
    if path.is_file():
        try:
            return load_cached(path)
        except PriorError:
            pass  # a damaged cache file: train it again
    if announce is not None:
        announce(f"training the default prior on {len(training_names(exclude=DEFAULT_EXCLUDED))} MERL fits "
                 f"(once; kept in {path})")
    prior = train_from_databases(("merl",), DEFAULT_EXCLUDED, progress=progress)
    prior.save(path)
    return prior


#: Priors kept in memory per process (one of 64 components is about 300 MB): a bench worker goes between
#: its fold's prior and the prior of all MERL.
PRIORS_IN_MEMORY = 2
_load_lock = threading.Lock()


@functools.lru_cache(maxsize=PRIORS_IN_MEMORY)
def _load_version(path, stamp):
    return Prior.load(path)


def load_cached(path) -> Prior:
    """The prior at ``path``, read once per process and version of the file (a service's runs, a bench
    worker's trials share it); a file that cannot be read raises its PriorError every time."""
    path = str(path)
    with _load_lock:
        return _load_version(path, os.stat(path).st_mtime_ns)


def load_prior(name=None, announce=None) -> Prior:
    """The prior a user named: ``None`` or ``"default"`` for :func:`default_prior`, else a file's path."""
    if name is None or str(name) == DEFAULT_NAME:
        return default_prior(announce=announce)
    path = Path(os.path.expanduser(str(name)))
    if not path.is_file():
        raise PriorError(f"prior {name}: no such file (give a file written by gonio prior train, or "
                         f"{DEFAULT_NAME!r})")
    return load_cached(path)


def describe(prior: Prior) -> dict:
    """A JSON-able summary: components, mapping, training materials."""
    return {"components": prior.n_components, "mapping": prior.mapping, "trained_on": list(prior.trained_on),
            "materials": len(prior.trained_on),
            "explained_variance_share": float(np.sum(prior.variances) / max(
                float(np.sum(prior.variances) + np.sum(prior.residual)), 1e-300))}
