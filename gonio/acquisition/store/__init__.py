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
use), and writers wait for each other up to :data:`BUSY_TIMEOUT_S`.  Other
processes may open the same file at the same time (WAL: readers never block
the writer).

Bad input (an unknown id, a NaN count, an entry not in the run's plan, a
state not in the list) raises before anything is written.

The modules: :mod:`.store` (the :class:`Store` class), :mod:`.schema` (the
tables, version :data:`SCHEMA_VERSION`, and opening or migrating a file),
:mod:`.connections` (per-thread connections and transactions),
:mod:`.checks` (argument checks), :mod:`.rows` (how rows read back),
:mod:`.export` (CSV and ``.npz`` files) and :mod:`.errors`.
"""

from __future__ import annotations

from .connections import BUSY_TIMEOUT_S
from .errors import DuplicateReading, InvalidInput, NotFound, StateError, StoreError
from .schema import SCHEMA_VERSION, DeviceKind
from .store import Store

__all__ = [
    "BUSY_TIMEOUT_S",
    "DeviceKind",
    "DuplicateReading",
    "InvalidInput",
    "NotFound",
    "SCHEMA_VERSION",
    "StateError",
    "Store",
    "StoreError",
]
