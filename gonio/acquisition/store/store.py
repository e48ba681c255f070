"""The :class:`Store` class: the queries and writes of plans, runs, readings, calibrations, events and devices.

Each method checks its arguments (:mod:`.checks`) before anything is
written, and runs each write as one transaction on the calling thread's
connection (:mod:`.connections`); rows read back as :mod:`.rows` says.
Run states and the changes allowed between them are
:class:`~gonio.acquisition.states.RunState` and
:data:`~gonio.acquisition.states.TRANSITIONS`; every change is also
recorded as an event of kind ``"state"``.  Times are Unix seconds
(``time.time()``).
"""

from __future__ import annotations

import json
import stat
import time as _time
import weakref
from pathlib import Path

from ..plan import Plan
from ..plan_file import PlanError
from ..run_options import RunOptionError, check_run_options
from ..states import READING_STATES, STOPPED_STATES, TRANSITIONS, EventKind, RunState
from . import checks, rows
from . import lock as writer_lock
from .connections import Connections
from .errors import DuplicateReading, InvalidInput, NotFound, ReadOnlyStore, StateError, StoreError
from .export import export_csv, export_npz
from .records import INSERT_EVENT, CalibrationRecords, DeviceRecords, EventRecords
from .schema import check_current, create_or_upgrade, schema_version

__all__ = ["Store"]

_SQLITE_MAGIC = b"SQLite format 3\x00"
_INSERT_READING = (f"INSERT INTO readings ({', '.join(rows.READING_COLUMNS[1:])}) "
                   f"VALUES ({', '.join('?' * len(rows.READING_COLUMNS[1:]))})")
_SELECT_READINGS = f"SELECT {', '.join(rows.READING_COLUMNS)} FROM readings"
_SELECT_RUNS = (f"SELECT {', '.join('r.' + name for name in rows.RUN_COLUMNS)}, "
                "(SELECT COUNT(*) FROM readings WHERE run_id = r.id) FROM runs r")


def _close(connections, writer):
    """Close ``connections``, then release ``writer`` (the writer lock, or None): once, at close or collection."""
    connections.close()
    if writer is not None:
        writer_lock.release(writer)


def _check_existing_file(path):
    """Refuse an existing ``path`` that cannot be a store (a FIFO, a device, a non-SQLite file), reading 16 bytes."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return
    except OSError as error:
        raise StoreError(f"store {path}: cannot be opened ({error.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        return  # said below, with the folder's own message
    if not stat.S_ISREG(st.st_mode):
        raise StoreError(f"store {path}: is not a regular file (a FIFO, a device or a socket)")
    if st.st_size:
        with open(path, "rb") as f:
            if f.read(len(_SQLITE_MAGIC)) != _SQLITE_MAGIC:
                raise StoreError(f"store {path}: is not a gonio store (not an SQLite file); "
                                 "give a new file name or an existing store")


def _state_event(state, previous, reason):
    """The data of a state change event, as stored."""
    return json.dumps({"state": state, "previous": previous, "reason": reason})


class Store(DeviceRecords, CalibrationRecords, EventRecords):
    """The sample store in the SQLite file ``path``: a writer (created with the schema if new), or a reader.

    A writer takes the file's writer lock (:mod:`.lock`): :class:`StoreLocked` if another process
    holds it; stores of one file in one process share it.  ``read_only=True`` takes no lock and
    opens an existing store of today's schema read-only: it reads while another process writes,
    and every write method raises :class:`ReadOnlyStore` before it touches the file.  Use as a
    context manager or call :meth:`close`.  Raises :class:`StoreError` if the file is not a gonio
    store, or was written with a newer schema than :data:`~gonio.acquisition.store.schema.SCHEMA_VERSION`.
    """

    def __init__(self, path, read_only=False):
        self.path = Path(path)
        self.read_only = bool(read_only)
        self._plan_entries = {}  # plan id -> {entry: cell}
        self._run_plans = {}  # run id -> plan id
        try:
            self.path.resolve()
        except (OSError, RuntimeError) as error:  # a symlink loop: RuntimeError in Python 3.11
            raise StoreError(f"store {self.path}: cannot be opened ({error})") from None
        if self.path.is_dir():
            raise StoreError(f"store {self.path}: is a folder; give a file name")
        if not self.path.parent.is_dir():
            raise StoreError(f"store {self.path}: folder {self.path.parent} does not exist")
        _check_existing_file(self.path)  # before the writer lock makes a sidecar file next to it
        if self.read_only and not self.path.is_file():
            raise StoreError(f"store {self.path}: no such file (a read-only store opens an existing store)")
        self._writer = None if self.read_only else writer_lock.acquire(self.path)
        self._connections = Connections(self.path, read_only=self.read_only)
        self._finalizer = weakref.finalize(self, _close, self._connections, self._writer)
        self._finalizer.atexit = False  # at exit the kernel drops the lock; daemon threads may still read
        try:
            with self._read() if self.read_only else self._write() as conn:
                (check_current if self.read_only else create_or_upgrade)(conn, self.path)
        except BaseException:
            self.close()
            raise

    # -- the file -------------------------------------------------------------

    def _conn(self):
        """This thread's connection."""
        return self._connections.get()

    def _write(self):
        """A write transaction (``BEGIN IMMEDIATE``), the one way to a write: :class:`ReadOnlyStore` if read-only."""
        if self._writer is None:
            raise ReadOnlyStore(f"store {self.path} is open read-only: it refuses every write, and wrote nothing; "
                                "open it as a writer (Store(path), one process at a time) to change it")
        self._writer.check(self.path)
        return self._connections.write()

    def _read(self):
        """A read transaction: one consistent snapshot for several SELECTs."""
        return self._connections.read()

    def schema_version(self) -> int:
        """The schema version recorded in the file."""
        return schema_version(self._conn())

    def journal_mode(self) -> str:
        """SQLite's journal mode of this store (``"wal"``)."""
        return self._conn().execute("PRAGMA journal_mode").fetchone()[0]

    def close(self):
        """Close the connections, let go of the writer lock; further calls raise StoreError in every thread.

        A thread using the store at that moment finishes its statement; its
        connection closes at its next call (which raises) or when it ends.

        A store garbage collected is closed the same way; one left open at exit lets go as its process ends.
        """
        self._finalizer()

    def release_thread(self):
        """Close the calling thread's connection (call it when a thread that used the store ends)."""
        self._connections.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # -- plans ----------------------------------------------------------------

    def add_plan(self, plan) -> int:
        """Store a plan (a :class:`Plan` or the plan file's dict, validated) and return its id.

        Raises :class:`InvalidInput` (with the :class:`PlanError`'s message) for an invalid plan.
        """
        if isinstance(plan, Plan):
            plan = plan.to_dict()
        try:
            checked = Plan.from_dict(plan, source="given to add_plan")
        except PlanError as error:
            raise InvalidInput(str(error)) from None
        text = json.dumps(plan, allow_nan=False)
        with self._write() as conn:
            cursor = conn.execute("INSERT INTO plans (created, json) VALUES (?, ?)", (_time.time(), text))
            plan_id = cursor.lastrowid
        self._plan_entries[plan_id] = checked.entry_cells()
        return plan_id

    def get_plan(self, plan_id) -> dict:
        """The plan file's dict of plan ``plan_id``; :class:`NotFound` if there is none."""
        plan_id = checks.row_id(plan_id, "plan id")
        row = self._conn().execute("SELECT json FROM plans WHERE id = ?", (plan_id,)).fetchone()
        if row is None:
            raise NotFound(f"no plan with id {plan_id}")
        return json.loads(row[0])

    def list_plans(self) -> list[dict]:
        """``[{"id", "created", "entries"}]`` of every stored plan, by id."""
        found = self._conn().execute("SELECT id, created, json FROM plans ORDER BY id").fetchall()
        return [{"id": r[0], "created": r[1], "entries": len(json.loads(r[2])["entries"])} for r in found]

    def _entries_of_plan(self, plan_id):
        entries = self._plan_entries.get(plan_id)
        if entries is None:
            data = self.get_plan(plan_id)
            entries = {int(e["entry"]): int(e["cell"]) for e in data["entries"]}
            self._plan_entries[plan_id] = entries
        return entries

    # -- runs -----------------------------------------------------------------

    def create_run(self, plan_id, device, reference=None, options=None) -> int:
        """A new run of plan ``plan_id`` in state ``created``; returns its id.

        ``device`` is the port URL (``socket://host:port``, ``/dev/ttyUSB0``) or
        ``"sim:<material>"``; ``reference`` the path or built-in name of a
        ground-truth table to score against (optional); ``options`` a JSON
        object of the engine's settings (exposure, ...; those the engine reads
        are checked: :mod:`gonio.acquisition.run_options`).
        """
        plan_id = checks.row_id(plan_id, "plan id")
        device = checks.text(device, "device")
        reference = checks.text(reference, "reference", optional=True)
        options_text = checks.json_text({} if options is None else options, "options", require_object=True)
        try:
            check_run_options(json.loads(options_text))
        except RunOptionError as error:
            raise InvalidInput(str(error)) from None
        with self._write() as conn:
            if conn.execute("SELECT 1 FROM plans WHERE id = ?", (plan_id,)).fetchone() is None:
                raise NotFound(f"no plan with id {plan_id}")
            cursor = conn.execute(
                "INSERT INTO runs (plan_id, device, state, created, reference, options) VALUES (?, ?, ?, ?, ?, ?)",
                (plan_id, device, RunState.CREATED, _time.time(), reference, options_text))
            run_id = cursor.lastrowid
            conn.execute(INSERT_EVENT, (run_id, _time.time(), EventKind.STATE,
                                         _state_event(RunState.CREATED, None, None)))
        self._run_plans[run_id] = plan_id
        return run_id

    def get_run(self, run_id) -> dict:
        """Run ``run_id`` as a dict: id, plan_id, device, state, created, started, finished, reason,
        reference, options (dict), ``readings`` (readings done) and ``planned`` (entries in its plan).
        :class:`NotFound` if there is none."""
        run_id = checks.row_id(run_id, "run id")
        row = self._conn().execute(_SELECT_RUNS + " WHERE r.id = ?", (run_id,)).fetchone()
        if row is None:
            raise NotFound(f"no run with id {run_id}")
        return rows.run_dict(row[:-1], row[-1], len(self._entries_of_plan(row[1])))

    def list_runs(self) -> list[dict]:
        """Every run (as :meth:`get_run`), by id."""
        found = self._conn().execute(_SELECT_RUNS + " ORDER BY r.id").fetchall()
        return [rows.run_dict(row[:-1], row[-1], len(self._entries_of_plan(row[1]))) for row in found]

    def _plan_of_run(self, conn, run_id):
        plan_id = self._run_plans.get(run_id)
        if plan_id is None:
            row = conn.execute("SELECT plan_id FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFound(f"no run with id {run_id}")
            plan_id = self._run_plans[run_id] = row[0]
        return plan_id

    def _check_run(self, run_id):
        run_id = checks.row_id(run_id, "run id")
        self._plan_of_run(self._conn(), run_id)
        return run_id

    def set_state(self, run_id, state, reason=None):
        """Change run ``run_id`` to ``state`` (a :class:`RunState` or its value), with an optional ``reason`` text.

        Allowed changes are :data:`~gonio.acquisition.states.TRANSITIONS` (and
        the present state again, which only updates the reason); others raise
        :class:`StateError`.  ``started`` is set the first time a run becomes
        ``running``; ``finished`` when it becomes one of
        :data:`~gonio.acquisition.states.STOPPED_STATES` (completed, aborted
        or failed; cleared when a failed run runs again).  A change keeps the
        reason stored before unless it gives one, except that a run becoming
        ``running`` again drops the reason it failed or was interrupted for.
        Records an event ``{"state", "previous", "reason"}`` of kind ``"state"``.
        """
        run_id = checks.row_id(run_id, "run id")
        if state not in tuple(RunState):
            raise InvalidInput(f"state {state!r} is not a run state; accepted: {', '.join(RunState)}")
        state = RunState(state)
        reason = checks.text(reason, "reason", optional=True)
        now = _time.time()
        with self._write() as conn:
            row = conn.execute("SELECT state FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFound(f"no run with id {run_id}")
            previous = row[0]
            if state != previous and state not in TRANSITIONS[previous]:
                allowed = ", ".join(TRANSITIONS[previous]) or "none, it is final"
                raise StateError(f"run {run_id} is {previous}; it cannot become {state} (allowed: {allowed})")
            running, stopped = state == RunState.RUNNING, state in STOPPED_STATES
            clear = running and previous != RunState.RUNNING  # the failure's reason no longer holds
            conn.execute(
                "UPDATE runs SET state = ?, reason = CASE WHEN ? THEN ? ELSE COALESCE(?, reason) END, "
                "started = CASE WHEN ? AND started IS NULL THEN ? ELSE started END, "
                "finished = CASE WHEN ? THEN COALESCE(finished, ?) WHEN ? THEN NULL ELSE finished END WHERE id = ?",
                (state, clear, reason, reason, running, now, stopped, now, running, run_id))
            conn.execute(INSERT_EVENT, (run_id, now, EventKind.STATE, _state_event(state, previous, reason)))

    def mark_interrupted(self) -> list[int]:
        """At start-up: every run left ``running`` (the process running it died) becomes ``interrupted``.

        Returns their ids.  Paused runs stay paused.  Only a writer can (a
        read-only store raises :class:`ReadOnlyStore`), and the writer lock
        means no other process is writing the store, so a run found
        ``running`` is one a dead process left; call it before this process
        starts runs of its own.
        """
        now = _time.time()
        with self._write() as conn:
            ids = [row[0] for row in conn.execute("SELECT id FROM runs WHERE state = ? ORDER BY id",
                                                  (RunState.RUNNING,))]
            reason = "the service stopped while the run was running"
            for run_id in ids:
                conn.execute("UPDATE runs SET state = ?, reason = ? WHERE id = ?",
                             (RunState.INTERRUPTED, reason, run_id))
                conn.execute(INSERT_EVENT, (run_id, now, EventKind.STATE,
                                             _state_event(RunState.INTERRUPTED, RunState.RUNNING, reason)))
        return ids

    # -- readings -------------------------------------------------------------

    def add_reading(self, run_id, entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain, flags, time,
                    reflectance=None, sigma=None) -> int:
        """Store one reading of plan entry ``entry`` (cell ``cell``) of run ``run_id``; returns its id.

        Committed to disk when this returns.  ``pose_deg``: the four arm
        angles in degrees; ``counts``: raw (r, g, b); ``dark``,
        ``full_well``: counts; ``exposure_ms`` > 0; ``gain`` >= 1; ``flags``
        the reply's status flags (int); ``time`` Unix seconds;
        ``reflectance``: calibrated (r, g, b) or None; ``sigma``: its
        standard deviation per channel (each >= 0), or None (unknown; always
        None without a reflectance).  Every number must be
        finite.  Raises :class:`NotFound` (run), :class:`InvalidInput`
        (a bad value, an entry not in the run's plan, a cell that is not the
        entry's), :class:`StateError` (the run is not running or paused) and
        :class:`DuplicateReading` (the entry has a reading; it is kept).
        """
        row = self._reading_row(run_id, entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain,
                                flags, time, reflectance, sigma)
        with self._write() as conn:
            self._check_accepting(conn, row[0])
            existing = conn.execute("SELECT id FROM readings WHERE run_id = ? AND entry = ?",
                                    (row[0], row[1])).fetchone()
            if existing is not None:
                raise DuplicateReading(row[0], row[1], existing[0])
            return conn.execute(_INSERT_READING, row).lastrowid

    def add_readings(self, run_id, readings) -> list[int | None]:
        """Store several readings of run ``run_id`` in one transaction; their ids, in order.

        ``readings``: tuples of :meth:`add_reading`'s arguments after the
        run id (``reflectance`` then ``sigma`` last, or left out).  All are validated
        before any is written, and all are committed to disk together when
        this returns: one disk flush for the lot, which is what lets a run
        store readings as fast as the rig takes them.  An entry that already
        has a reading is skipped and its id is ``None`` (the stored reading
        is kept), so a batch retried after a crash does not fail; every
        other error is raised as by :meth:`add_reading` and stores nothing.
        """
        found = [self._reading_row(run_id, *reading) for reading in readings]
        if not found:
            return []
        ids = []
        with self._write() as conn:
            self._check_accepting(conn, found[0][0])
            for row in found:
                existing = conn.execute("SELECT id FROM readings WHERE run_id = ? AND entry = ?",
                                        (row[0], row[1])).fetchone()
                ids.append(None if existing is not None else conn.execute(_INSERT_READING, row).lastrowid)
        return ids

    def _reading_row(self, run_id, *reading):
        """The checked values of one reading (:func:`.checks.reading_values`), after its run id."""
        run_id = checks.row_id(run_id, "run id")
        row = checks.reading_values(*reading)
        entry, cell = row[:2]
        entries = self._entries_of_plan(self._plan_of_run(self._conn(), run_id))
        if entry not in entries:
            raise InvalidInput(f"entry {entry} is not in the plan of run {run_id}")
        if entries[entry] != cell:
            raise InvalidInput(f"entry {entry} of run {run_id}'s plan is cell {entries[entry]}, not cell {cell}")
        return (run_id, *row)

    @staticmethod
    def _check_accepting(conn, run_id):
        state = conn.execute("SELECT state FROM runs WHERE id = ?", (run_id,)).fetchone()[0]
        if state not in READING_STATES:
            raise StateError(f"run {run_id} is {state}; readings are accepted while it is "
                             f"{' or '.join(READING_STATES)}")

    def measured_entries(self, run_id) -> set[int]:
        """Entry numbers of run ``run_id`` that have a reading (what a resumed run skips)."""
        run_id = self._check_run(run_id)
        found = self._conn().execute("SELECT entry FROM readings WHERE run_id = ?", (run_id,))
        return {row[0] for row in found}

    def reading_count(self, run_id) -> int:
        """Number of readings of run ``run_id``."""
        run_id = self._check_run(run_id)
        return self._conn().execute("SELECT COUNT(*) FROM readings WHERE run_id = ?", (run_id,)).fetchone()[0]

    def readings(self, run_id, after=0, limit=1000) -> list[dict]:
        """Up to ``limit`` (1..100000) readings of run ``run_id`` with id > ``after``, by id.

        Page with ``after = last["id"]``.  Each is a dict: id, run_id, entry,
        cell, pose_deg [4], counts [3], dark, full_well, exposure_ms, gain,
        flags, time, reflectance [3] or None, sigma [3] or None (the
        reflectance's standard deviation; None: unknown or not calibrated).
        """
        run_id = self._check_run(run_id)
        after, limit = checks.page(after, limit)
        found = self._conn().execute(_SELECT_READINGS + " WHERE run_id = ? AND id > ? ORDER BY id LIMIT ?",
                                    (run_id, after, limit)).fetchall()
        return [rows.reading_dict(row) for row in found]

    def reading_arrays(self, run_id) -> dict:
        """Every reading of run ``run_id`` as numpy arrays, in measurement (id) order, for the reconstructor.

        Keys: ``ids``, ``entries``, ``cells`` (int64 ``(n,)``), ``pose_deg``
        ``(n, 4)``, ``counts`` ``(n, 3)``, ``dark``, ``full_well``,
        ``exposure_ms``, ``time`` (float ``(n,)``), ``gain``, ``flags``
        (int64 ``(n,)``), ``reflectance`` ``(n, 3)`` (NaN where not
        calibrated), ``sigma`` ``(n, 3)`` (its standard deviation; NaN where
        unknown or not calibrated).  A cell a plan measures twice appears twice; average
        before reconstructing.
        """
        run_id = self._check_run(run_id)
        found = self._conn().execute(_SELECT_READINGS + " WHERE run_id = ? ORDER BY id", (run_id,)).fetchall()
        return rows.reading_arrays(found)

    def reading_rows(self, run_id) -> tuple[int, list[tuple]]:
        """``(plan_id, rows)`` of run ``run_id``, read in one snapshot: what the exports write.

        ``rows``: every reading as the table holds it (a tuple in the order of
        :data:`~gonio.acquisition.store.rows.READING_COLUMNS`, None where not
        calibrated), in id order.
        """
        run_id = self._check_run(run_id)
        with self._read() as conn:
            found = conn.execute(_SELECT_READINGS + " WHERE run_id = ? ORDER BY id", (run_id,)).fetchall()
            plan_id = conn.execute("SELECT plan_id FROM runs WHERE id = ?", (run_id,)).fetchone()[0]
        return plan_id, found

    def export_csv(self, run_id, path):
        """Write run ``run_id``'s readings to a CSV file (atomically): :func:`.export.export_csv`."""
        export_csv(self, run_id, path)

    def export_npz(self, run_id, path):
        """Write run ``run_id``'s readings to a NumPy ``.npz`` file (atomically): :func:`.export.export_npz`."""
        export_npz(self, run_id, path)
