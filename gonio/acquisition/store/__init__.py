"""The sample store: plans, runs, readings, calibrations, events and devices in one SQLite file.

Every reading is committed to disk (``journal_mode=WAL``,
``synchronous=FULL``) before :meth:`Store.add_reading` returns, so whatever
reports a reading (the API, a progress line) reports one that survives a
crash, and a run that dies is resumed from :meth:`Store.measured_entries`.
Readings are keyed by ``(run, entry)`` -- the plan entry's number, its
identity (:mod:`gonio.acquisition.plan`) -- and a second reading of the same
entry is refused (:class:`DuplicateReading`), never stored twice::

    from gonio.acquisition.states import RunState
    from gonio.acquisition.store import Store

    with Store("gonio.db") as store:
        run_id = store.create_run(store.add_plan(plan), "sim:glossy-plastic")
        store.set_state(run_id, RunState.RUNNING)
        store.add_reading(run_id, entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain, flags, time)
        done = store.measured_entries(run_id)   # what a resumed run skips
        store.export_csv(run_id, "run.csv")

Threads: one :class:`Store` may be shared by the API server's threads and the
run engine's; each thread gets its own SQLite connection (created on first
use), and writers wait for each other up to :data:`BUSY_TIMEOUT_S`.

Processes: one writer process per store file.  ``Store(path)`` takes the
file's writer lock (an exclusive ``flock`` on ``<path>-lock``, which names
the holder: pid, host, command line, start time), so a second process that
opens the same file as a writer -- another ``gonio acquire`` or ``gonio
serve`` -- is refused at once with :class:`StoreLocked` and cannot change
the first one's runs.  The kernel drops the lock when its process ends, even
by SIGKILL, so a dead writer's lock file never blocks; the next writer's
:meth:`Store.mark_interrupted` then finds the runs it left ``running``.
Several writer stores of one file in one process share the lock (the last
one closed releases it).  Any number of read-only stores, in any process,
read the file while the writer writes (WAL: readers never block the
writer); a read-only store takes no lock, needs an existing store of today's
schema, and refuses every write with :class:`ReadOnlyStore`::

    try:
        store = Store("gonio.db")
    except StoreLocked as error:     # "store gonio.db is in use by pid 1234 (gonio acquire ...) since 13:02:11; ..."
        store = Store("gonio.db", read_only=True)
        print(error.holder["pid"], store.get_run(run_id)["state"])

Bad input (an unknown id, a NaN count, an entry not in the run's plan, a
state not in the list) raises before anything is written.

The modules: :mod:`.store` (the :class:`Store` class), :mod:`.schema` (the
tables, version :data:`SCHEMA_VERSION`, and opening or migrating a file),
:mod:`.connections` (per-thread connections and transactions),
:mod:`.lock` (the writer lock), :mod:`.checks` (argument checks),
:mod:`.rows` (how rows read back), :mod:`.export` (CSV and ``.npz`` files)
and :mod:`.errors`.
"""

from __future__ import annotations

from .connections import BUSY_TIMEOUT_S
from .errors import DuplicateReading, InvalidInput, NotFound, ReadOnlyStore, StateError, StoreError, StoreLocked
from .schema import SCHEMA_VERSION, DeviceKind
from .store import Store

__all__ = [
    "BUSY_TIMEOUT_S",
    "DeviceKind",
    "DuplicateReading",
    "InvalidInput",
    "NotFound",
    "ReadOnlyStore",
    "SCHEMA_VERSION",
    "StateError",
    "Store",
    "StoreError",
    "StoreLocked",
]
