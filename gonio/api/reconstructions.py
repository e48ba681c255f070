"""The online reconstruction of each run a service follows, and the reference tables they score against.

A run started or resumed through the service gets an
:class:`~gonio.acquisition.online.OnlineReconstruction` that listens to the
engine and reconstructs the table every :meth:`Reconstructions.every_of`
readings; its final table goes to ``DB.d/run-ID.binary``
(:meth:`Reconstructions.table_path`).  Its worker ends with the run (failed,
interrupted, aborted, completed and reconstructed); starting or resuming the
run again calls :meth:`Reconstructions.ensure`, which keeps a worker that has
not ended yet going or starts a new one.  Each new reconstruction of a run (a
resume after an error, a final table remade after a crash) bumps the run's
generation, so the files made from an older one are told apart.  One that
ended with nothing to show (no estimate, no error) is forgotten: the run's
view then comes from its stored events::

    reconstructions = Reconstructions(store, engine, data_dir)
    online = reconstructions.ensure(store.get_run(run_id))
    online.status()["version"]
    reconstructions.stop()
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

from ..acquisition.online import OnlineReconstruction

#: Online reconstruction every this share of a plan's entries, at least :data:`MIN_EVERY` readings.
EVERY_SHARE = 0.2
MIN_EVERY = 1000


class Reconstructions:
    """The online reconstructions of a service's runs, by run id.

    Parameters
    ----------
    store : Store
        The service's store (the reconstructions read the readings from it and record their events).
    engine : RunEngine
        The engine whose readings the reconstructions follow.
    data_dir : path
        Where the final tables go (``run-ID.binary``).
    every : int, optional
        Readings between two reconstructions for runs that do not say (default a fifth of the plan,
        at least :data:`MIN_EVERY`).
    prior : :class:`~gonio.reconstruction.prior.Prior`, optional
        The final tables are made by method ``prior`` with it (default: ``fast``).
    """

    def __init__(self, store, engine, data_dir, every=None, prior=None):
        self.store = store
        self.prior = prior
        self.engine = engine
        self.data_dir = Path(data_dir)
        self.every = every
        self._lock = threading.Lock()
        self._online: dict[int, OnlineReconstruction] = {}
        self._generation: dict[int, int] = {}
        self._references: dict[str, object] = {}
        self._reference_lock = threading.Lock()

    def table_path(self, run_id):
        """Where the final table of a run is written."""
        return self.data_dir / f"run-{run_id}.binary"

    def reference_table(self, name):
        """A reference table by built-in name or path, loaded once (rendering one takes seconds)."""
        from ..reconstruction.materials import load_material

        with self._reference_lock:
            table = self._references.get(name)
            if table is None:
                table = load_material(name)
                table.setflags(write=False)
                self._references[name] = table
            return table

    def every_of(self, run):
        """Readings between two reconstructions of ``run`` (its ``every`` option, else the service's)."""
        every = (run.get("options") or {}).get("every") or self.every
        if every:
            return int(every)
        return max(MIN_EVERY, int(math.ceil(EVERY_SHARE * max(run["planned"], 1))))

    def get(self, run_id):
        """The run's online reconstruction, or None if the service started none (or it ended with nothing)."""
        online = self._online.get(run_id)
        if online is not None and _nothing_to_show(online):
            with self._lock:
                if self._online.get(run_id) is online:
                    del self._online[run_id]
            return None
        return online

    def generation(self, run_id):
        """How many reconstructions the service has started for the run (0: none)."""
        return self._generation.get(run_id, 0)

    def ensure(self, run):
        """The run's online reconstruction, started if it has none going (call it after a start or resume).

        One whose worker is still going is kept (:meth:`OnlineReconstruction.renew
        <gonio.acquisition.online.OnlineReconstruction.renew>`), as is the
        final one of a completed run; one that ended with the run (failed,
        interrupted) or in an error is replaced.
        """
        run_id = run["id"]
        with self._lock:
            self._forget_ended()
            online = self._online.get(run_id)
            if online is not None and online.error is None and (online.final_table is not None or online.renew()):
                return online
            if online is not None:
                online.detach()
            reference = run.get("reference")
            online = OnlineReconstruction(
                self.store, run_id, every=self.every_of(run), output=self.table_path(run_id),
                reference=(lambda: self.reference_table(reference)) if reference else None, prior=self.prior)
            online.attach(self.engine).start()
            self._online[run_id] = online
            self._generation[run_id] = self._generation.get(run_id, 0) + 1
            return online

    def _forget_ended(self):
        """Drop the reconstructions that ended with nothing to show (called with ``_lock`` held)."""
        for run_id, online in list(self._online.items()):
            if _nothing_to_show(online):
                del self._online[run_id]

    def stop(self, timeout=5.0):
        """Stop every reconstruction (each waits at most ``timeout`` seconds)."""
        for online in list(self._online.values()):
            online.stop(timeout=timeout)


def _nothing_to_show(online):
    """The reconstruction ended without an estimate or an error: the run's stored events say as much."""
    return online.done.is_set() and online.error is None and online.version == 0


__all__ = ["EVERY_SHARE", "MIN_EVERY", "Reconstructions"]
