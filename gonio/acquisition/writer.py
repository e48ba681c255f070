"""The batched writer of a run: commits its readings in a thread of its own.

The store commits readings to disk (an fsync) before it returns; done in
the writer's thread, that wait overlaps the run's next moves and exposures
instead of adding to them, and the readings that arrive within
:data:`COMMIT_WAIT_S` of the first of a batch (at most :data:`WRITE_BATCH`)
are committed together, in one transaction.  ``committed`` is called in the
writer's thread for each reading once its transaction is committed, never
before, so whoever it tells hears only of stored readings::

    writer = ReadingWriter(store, run_id, committed=lambda entry, cell, reading_id, rho: ...)
    writer.put(reading_args(entry, cell, pose_deg, reading), rho, sigma)   # returns at once
    writer.drain()          # every reading put so far is committed (re-raises the writer's error)
    writer.close()          # drains and ends the thread (and closes its store connection)

A reading still queued when the process dies was never committed and is
measured again on resume; one the store already holds (skipped by
``Store.add_readings``) counts as done.  After an error nothing more is
stored: ``put`` and ``drain`` raise it, and the run fails.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

__all__ = ["COMMIT_WAIT_S", "ReadingWriter", "WRITE_BATCH", "WRITE_QUEUE", "reading_args"]

log = logging.getLogger(__name__)

#: Readings measured but not yet committed, at most (the writer thread's queue).
WRITE_QUEUE = 2048
#: Most readings the writer commits in one transaction.
WRITE_BATCH = 256
#: Seconds the writer gathers readings after the first of a batch before it commits them: a
#: transaction per reading cost a disk flush each, CPU the rig's own exchanges need.  Nothing is
#: reported before its commit, so a reading is at most this much later in the progress, and a
#: crash inside the window loses only readings nobody heard of, which the resumed run measures again.
COMMIT_WAIT_S = 0.05


def reading_args(index, cell, pose_deg, reading):
    """The positional arguments of ``store.add_reading`` after the run id (reflectance apart)."""
    return (index, cell, pose_deg, [float(c) for c in reading.counts], float(reading.dark),
            float(reading.full_well), float(reading.exposure_ms), int(reading.gain), int(reading.flags),
            float(reading.time))


class ReadingWriter:
    """Commits a run's readings in batches, in a thread of its own, while the run goes on measuring.

    Parameters
    ----------
    store : gonio.acquisition.store.Store
    run_id
    committed : callable
        ``committed(entry, cell, reading_id, reflectance)``, called in the
        writer's thread after each reading's transaction is committed
        (``reading_id`` None: the store held the entry already).
    """

    def __init__(self, store, run_id, committed):
        self.store = store
        self.run_id = run_id
        self.committed = committed
        self.queue = queue.Queue(maxsize=WRITE_QUEUE)
        self.error = None
        self.thread = threading.Thread(target=self._loop, name=f"gonio-run-{run_id}-writer", daemon=True)
        self.thread.start()

    def put(self, args, rho, sigma=None):
        """Queue one reading (:func:`reading_args`, its reflectance (None when saturated) and the
        reflectance's standard deviation (None: unknown))."""
        if self.error is not None:
            raise self.error
        self.queue.put((args, rho, sigma))

    def drain(self):
        """Wait until every queued reading is committed; re-raises the writer's error."""
        self.queue.join()
        if self.error is not None:
            raise self.error

    def close(self):
        """Commit what is queued and end the thread."""
        self.queue.put(None)
        self.thread.join()

    def _loop(self):
        while True:
            batch = [self.queue.get()]
            # What arrives within COMMIT_WAIT_S goes into the same transaction:
            # one disk flush for the lot, so the writer keeps up with the rig.
            deadline = time.monotonic() + COMMIT_WAIT_S
            while len(batch) < WRITE_BATCH and batch[-1] is not None:
                left = deadline - time.monotonic()
                try:
                    batch.append(self.queue.get(timeout=left) if left > 0 else self.queue.get_nowait())
                except queue.Empty:
                    break
            readings = [item for item in batch if item is not None]
            try:
                if readings and self.error is None:  # after an error the run fails; nothing more is stored
                    self._commit(readings)
            except BaseException as error:
                self.error = error
            finally:
                for _ in batch:
                    self.queue.task_done()
            if batch[-1] is None:
                self._release()
                return

    def _release(self):
        """The thread ends: its SQLite connection is closed now, not when some other thread opens one."""
        try:
            self.store.release_thread()
        except Exception:  # everything is committed by now: only the connection is left open
            log.exception("could not close the store connection of run %s's writer", self.run_id)

    def _commit(self, readings):
        # None: stored already (by a writer of a process that died): nothing lost
        ids = self.store.add_readings(self.run_id, [(*args, rho, sigma) for args, rho, sigma in readings])
        for (args, rho, _), reading_id in zip(readings, ids):
            self.committed(args[0], args[1], reading_id, rho)
