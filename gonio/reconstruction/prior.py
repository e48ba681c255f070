"""A learned prior: principal components of measured BRDFs in Nielsen's mapped log domain.

Real materials are far from arbitrary: their tables lie close to a
low-dimensional subspace once mapped to a log domain.  Two mappings:
``"nielsen"``, as Nielsen, Jensen and Ramamoorthi (ACM TOG 34(6), 2015) map
them, ``log((rho * w + eps) / (rho_ref * w + eps))`` with ``w = cos theta_i
* cos theta_o`` and ``rho_ref`` the median table of the database (the
``pca`` baseline's), and ``"log"`` (the default), ``log(rho + eps)`` with
``eps`` chosen per sample as ``fast`` chooses it for its readings: ``fast``'s own domain, which does not
discount the grazing cells a rig cannot reach, where the prior matters most.

:class:`Prior` holds that subspace over the valid cells of the MERL grid (the mean, the leading components and their
variances, and what the components leave unexplained per cell), and
:func:`train_prior` builds it from a stream of tables::

    from gonio.reconstruction.prior import Prior, train_prior

    prior = train_prior(tables, names)          # tables: an iterable, one table at a time
    prior.save("prior.npz")
    prior = Prior.load("prior.npz")
    mapped = prior.map_values(cells, values)    # readings into the prior's domain

Each channel of each training material is one sample (the components are
shared by the channels, each channel gets its own coefficients), so 94
materials give 282 samples.  Training never holds more than one table and
one column block of the samples in memory: the mapped samples go to a
scratch file on disk, the ``n x n`` Gram matrix is accumulated block by
block, and the components are its eigenvectors mapped back
(:func:`train_prior`).  A prior of 64 components over the 1.1 M valid cells
is about 300 MB: it belongs in a cache, never in a repository.  The fits
that use it are in :mod:`.prior_fit`.
"""

from __future__ import annotations

import functools
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import GonioError
from .geometry import geometric_valid_mask, io_from_half_diff
from .grid import GRID_SHAPE, TABLE_SHAPE, cell_angles
from .transforms import floored, log_offsets, to_log

__all__ = ["DEFAULT_COMPONENTS", "MAPPING_EPSILON", "Prior", "PriorError", "cosine_weights", "train_prior",
           "valid_position"]

#: Nielsen's offset of the mapping, in reflectance units.
MAPPING_EPSILON = 1e-3
#: Components kept by :func:`train_prior` unless told otherwise.
DEFAULT_COMPONENTS = 64
#: Cells per column block while training (about 75 MB of float32 per block for 282 samples).
BLOCK_CELLS = 1 << 16
FORMAT_VERSION = 1


class PriorError(GonioError, ValueError):
    """A prior file that cannot be used, or a training request that cannot be met."""


@functools.lru_cache(maxsize=1)
def _valid_flat():
    flat = np.flatnonzero(geometric_valid_mask())
    flat.setflags(write=False)
    return flat


@functools.lru_cache(maxsize=1)
def _position_table():
    position = np.full(int(np.prod(GRID_SHAPE)), -1, dtype=np.int64)
    position[_valid_flat()] = np.arange(_valid_flat().size)
    position.setflags(write=False)
    return position


def valid_position(cells):
    """Position of flat grid ``cells`` in the list of valid cells (-1 for a cell below the horizon)."""
    return _position_table()[np.asarray(cells, dtype=np.int64)]


@functools.lru_cache(maxsize=1)
def cosine_weights():
    """``cos theta_i * cos theta_o`` of every valid cell (float32, in :func:`valid_position` order)."""
    theta_h, theta_d, phi_d = cell_angles(_valid_flat())
    wi, wo = io_from_half_diff(theta_h, 0.0, theta_d, phi_d)
    w = np.maximum(wi[..., 2] * wo[..., 2], 0.0).astype(np.float32)
    w.setflags(write=False)
    return w


def _weighted(table_or_values, weights):
    return np.maximum(np.asarray(table_or_values, dtype=np.float64), 0.0) * weights[:, None]


@dataclass(frozen=True, eq=False)
class Prior:
    """A basis of mapped log tables over the valid cells (``D`` = 1,111,432 of them).

    Attributes
    ----------
    reference : float32 ``(D,)``
        ``rho_ref * w``: the median training table, cosine weighted.
    mean : float32 ``(D,)``
        The mean mapped sample.
    components : float32 ``(k, D)``
        Orthonormal principal directions, leading first.
    variances : float64 ``(k,)``
        The variance of the training samples along each of them.
    residual : float32 ``(D,)``
        Per cell, the training samples' mean square left after the ``k``
        components (in-sample: a floor for what a new material leaves).
    epsilon : float
        The mapping's offset.
    trained_on : tuple of str
        Qualified names (``merl/alum-bronze``) of the training materials.
    """

    reference: np.ndarray
    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    residual: np.ndarray
    epsilon: float = MAPPING_EPSILON
    trained_on: tuple = field(default=())
    #: ``"nielsen"``: ``log((rho w + eps) / (rho_ref w + eps))``; ``"log"``: ``log(rho + eps)`` with each
    #: sample's ``eps`` chosen as ``fast`` chooses it for readings (:func:`~.transforms.log_offsets`).
    mapping: str = "nielsen"

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    def truncated(self, k):
        """The same prior with only its ``k`` leading components (the rest counted as residual)."""
        k = int(k)
        if not 1 <= k <= self.n_components:
            raise PriorError(f"a prior of {self.n_components} components cannot keep {k}")
        dropped = self.components[k:]
        residual = self.residual + (self.variances[k:, None] * dropped * dropped).sum(axis=0).astype(np.float32)
        return Prior(self.reference, self.mean, self.components[:k], self.variances[:k], residual,
                     self.epsilon, self.trained_on, self.mapping)

    # ----------------------------------------------------------------- the mapping

    def map_values(self, cells, values, eps=None):
        """``(m, 3)`` mapped values of readings ``values`` ``(m, 3)`` at valid flat ``cells`` ``(m,)``."""
        position = valid_position(cells)
        if np.any(position < 0):
            raise PriorError("a cell below the horizon has no place in the prior")
        if self.mapping == "log":
            return to_log(np.asarray(values, dtype=np.float64), eps)
        w = cosine_weights()[position]
        ref = self.reference[position].astype(np.float64)[:, None]
        return np.log(_weighted(values, w) + self.epsilon) - np.log(ref + self.epsilon)

    def map_sigma(self, cells, values, sigma, eps=None):
        """First-order sd ``(m, 3)`` of the mapped values of readings with sd ``sigma`` (0 where unknown)."""
        sigma = np.where(np.isfinite(sigma) & (np.asarray(sigma) > 0), sigma, 0.0)
        if self.mapping == "log":
            return sigma / (floored(values, eps) + eps)
        w = cosine_weights()[valid_position(cells)][:, None]
        return w * sigma / (_weighted(values, w[:, 0]) + self.epsilon)

    def unmap(self, mapped):
        """Reflectance ``(D, 3)`` of mapped values over all valid cells ``(D, 3)`` (0 where w is 0)."""
        w = cosine_weights().astype(np.float64)[:, None]
        ref = self.reference.astype(np.float64)[:, None]
        weighted = np.exp(mapped) * (ref + self.epsilon) - self.epsilon
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = np.where(w > 0, np.maximum(weighted, 0.0) / w, 0.0)
        return rho

    # ----------------------------------------------------------------- files

    def save(self, path):
        """Write the prior to ``path`` (``.npz``, uncompressed: the components do not compress)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        with open(partial, "wb") as f:
            np.savez(f, format_version=np.int64(FORMAT_VERSION), reference=self.reference, mean=self.mean,
                     components=self.components, variances=self.variances, residual=self.residual,
                     epsilon=np.float64(self.epsilon), trained_on=np.array(self.trained_on, dtype=str),
                     mapping=np.array(self.mapping))
        partial.replace(path)
        return path

    @classmethod
    def load(cls, path):
        """Read a prior written by :meth:`save`; a :class:`PriorError` naming the problem otherwise."""
        path = Path(path)
        try:
            with open(path, "rb") as f:
                if f.read(4) != b"PK\x03\x04":
                    raise PriorError(f"prior {path}: not a gonio prior file (not an .npz archive)")
            with np.load(path, allow_pickle=False) as data:
                version = int(data["format_version"])
                if version != FORMAT_VERSION:
                    raise PriorError(f"prior {path}: format version {version}, expected {FORMAT_VERSION}")
                prior = cls(data["reference"], data["mean"], data["components"], data["variances"],
                            data["residual"], float(data["epsilon"]), tuple(str(n) for n in data["trained_on"]),
                            str(data["mapping"]) if "mapping" in data else "nielsen")
        except PriorError:
            raise
        except FileNotFoundError:
            raise PriorError(f"prior {path}: no such file") from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            raise PriorError(f"prior {path}: not a gonio prior file ({type(error).__name__}: {error})") from None
        d = _valid_flat().size
        k = prior.components.shape[0] if prior.components.ndim == 2 else 0
        shapes_ok = (prior.components.ndim == 2 and prior.components.shape[1] == d and k >= 1
                     and prior.mean.shape == (d,) and prior.reference.shape == (d,)
                     and prior.residual.shape == (d,) and prior.variances.shape == (k,))
        if not shapes_ok:
            raise PriorError(f"prior {path}: arrays of the wrong shape for the MERL grid's {d} valid cells")
        return prior


# --------------------------------------------------------------------------- training


def _spool(tables, n, store, progress, mapping="nielsen"):
    """Write ``rho * w`` of each table's channels into rows of ``store`` ``(3 n, D)``; returns tables read."""
    flat, w = _valid_flat(), cosine_weights()
    count = 0
    for table in tables:
        if count == n:
            raise PriorError(f"more tables than the {n} names given")
        table = np.asarray(table)
        if table.shape != TABLE_SHAPE:
            raise PriorError(f"training table {count} has shape {table.shape}, expected {TABLE_SHAPE}")
        values = table.reshape(-1, 3)[flat]
        if not np.all(np.isfinite(values)):
            raise PriorError(f"training table {count} holds NaN or infinite values at valid cells")
        if mapping == "log":
            rho = np.maximum(values, 0.0)
            eps = log_offsets(values)  # as fast maps its readings: the fit then works in the training's domain
            store[3 * count:3 * count + 3] = np.log(rho + eps).T.astype(np.float32)
        else:
            store[3 * count:3 * count + 3] = _weighted(values, w).T.astype(np.float32)
        count += 1
        if progress is not None:
            progress("tables", count, n)
    if count != n:
        raise PriorError(f"{count} tables for {n} names")
    return count


def train_prior(tables, names, *, components=DEFAULT_COMPONENTS, epsilon=MAPPING_EPSILON, scratch=None,
                progress=None, mapping="log"):
    """A :class:`Prior` from training tables, streamed one at a time.

    Parameters
    ----------
    tables : iterable of ``(90, 90, 180, 3)`` arrays
        The training materials, in the order of ``names`` (a generator is
        best: only one table is alive at a time).
    names : sequence of str
        Their qualified names, recorded in the prior.
    components : int
        Leading components kept (at most ``3 * len(names) - 1``).
    scratch : path, optional
        Folder for the scratch file of mapped samples (``3 n x D`` float32,
        about 13 MB per material); default: the system's temporary folder.
    progress : callable, optional
        Called as ``progress(stage, done, total)``.

    How: the samples ``rho * w`` go to a memory-mapped scratch file; then
    block by block over the cells, the median sample (``rho_ref * w``), the
    mapping, the mean and the Gram matrix ``C C^T`` of the centred samples
    are formed, and the centred block is written back; the eigenvectors of
    the Gram matrix give the components ``C^T v / sqrt(lambda)`` and the
    per-cell residual in one more pass.
    """
    names = tuple(str(n) for n in names)
    n = len(names)
    if n < 2:
        raise PriorError("a prior needs at least two training materials")
    samples = 3 * n
    k = int(components)
    if not 1 <= k < samples:
        raise PriorError(f"{k} components from {n} materials: keep between 1 and {samples - 1}")
    d = _valid_flat().size
    with tempfile.TemporaryDirectory(prefix="gonio-prior-", dir=scratch) as folder:
        store = np.lib.format.open_memmap(Path(folder) / "samples.npy", mode="w+", dtype=np.float32,
                                          shape=(samples, d))
        _spool(tables, n, store, progress, mapping)
        reference = np.empty(d, dtype=np.float32)
        mean = np.empty(d, dtype=np.float32)
        gram = np.zeros((samples, samples))
        blocks = range(0, d, BLOCK_CELLS)
        for b, start in enumerate(blocks):
            stop = min(start + BLOCK_CELLS, d)
            block = np.asarray(store[:, start:stop], dtype=np.float64)
            ref = np.median(block, axis=0)
            mapped = block if mapping == "log" else np.log(block + epsilon) - np.log(ref + epsilon)
            mu = mapped.mean(axis=0)
            centred = mapped - mu
            gram += centred @ centred.T
            reference[start:stop], mean[start:stop] = ref, mu
            store[:, start:stop] = centred
            if progress is not None:
                progress("gram", b + 1, len(blocks))
        eigenvalues, eigenvectors = np.linalg.eigh(gram)
        order = np.argsort(eigenvalues)[::-1][:k]
        lam = np.maximum(eigenvalues[order], 1e-12)
        v = eigenvectors[:, order]
        basis = np.empty((k, d), dtype=np.float32)
        residual = np.empty(d, dtype=np.float32)
        project = (v / np.sqrt(lam)).T
        for b, start in enumerate(blocks):
            stop = min(start + BLOCK_CELLS, d)
            centred = np.asarray(store[:, start:stop], dtype=np.float64)
            u = project @ centred
            basis[:, start:stop] = u
            left = centred - (v * np.sqrt(lam)) @ u
            residual[start:stop] = np.mean(left * left, axis=0)
            if progress is not None:
                progress("components", b + 1, len(blocks))
        del store
    return Prior(reference, mean, basis, lam / (samples - 1), residual, float(epsilon), names, mapping)
