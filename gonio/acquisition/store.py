"""The sample store: plans, runs, readings, calibrations, events and devices in one SQLite file.

Every reading is committed to disk (``journal_mode=WAL``,
``synchronous=FULL``) before :meth:`Store.add_reading` returns, so whatever
reports a reading (the API, a progress line) reports one that survives a
crash, and a run that dies is resumed from :meth:`Store.measured_entries`.
Readings are keyed by ``(run, entry)`` -- the plan entry's number, its
identity (:mod:`gonio.acquisition.plan`) -- and a second reading of the same
entry is refused (:class:`DuplicateReading`), never stored twice.

Threads: one :class:`Store` may be shared by the API server's threads and the
run engine's; each thread gets its own SQLite connection (created on first
use), and writers wait for each other up to :data:`BUSY_TIMEOUT_S`.  Other
processes may open the same file at the same time (WAL: readers never block
the writer).

Schema (version :data:`SCHEMA_VERSION`, in table ``meta``)::

    meta(key TEXT PRIMARY KEY, value TEXT)                 -- schema_version
    plans(id INTEGER PRIMARY KEY, created REAL, json TEXT)  -- the plan file's structure
    runs(id INTEGER PRIMARY KEY, plan_id -> plans, device TEXT, state TEXT,
         created REAL, started REAL, finished REAL, reason TEXT,
         reference TEXT, options TEXT)                     -- options: JSON object
    readings(id INTEGER PRIMARY KEY, run_id -> runs, entry INTEGER, cell INTEGER,
             la, le, sa, se REAL (degrees), r, g, b REAL (raw counts), dark REAL,
             full_well REAL, exposure_ms REAL, gain INTEGER, flags INTEGER, time REAL,
             reflectance_r, reflectance_g, reflectance_b REAL (NULL: not calibrated),
             UNIQUE(run_id, entry))
    events(id INTEGER PRIMARY KEY, run_id -> runs (NULL: the service), time REAL,
           kind TEXT, data TEXT)                           -- data: JSON
    calibrations(id INTEGER PRIMARY KEY, run_id -> runs, time REAL, exposure_ms REAL,
                 gain INTEGER, ref_r, ref_g, ref_b REAL, dark REAL)
    devices(id INTEGER PRIMARY KEY, created REAL, kind TEXT ('port' | 'simulator'),
            spec TEXT)                                     -- spec: JSON object (since version 2)

Version 2 added ``devices`` (the rigs a service has registered, so that a
restarted service knows them again); a version 1 file is migrated when it is
opened (the table is created, nothing else changes).

Times are Unix seconds (``time.time()``).  Run states and the changes
allowed between them are :data:`STATES` and :data:`TRANSITIONS`; every
change is also recorded as an event of kind ``"state"``.

Bad input (an unknown id, a NaN count, an entry not in the run's plan, a
state not in the list) raises before anything is written.
"""

from __future__ import annotations

import csv
import enum
import io
import json
import math
import sqlite3
import threading
import time as _time
import weakref
from pathlib import Path

import numpy as np

from ..errors import GonioError
from ..files import write_atomic
from .plan import Plan
from .plan_file import PlanError
from .states import FINAL_STATES, READING_STATES, STOPPED_STATES, TRANSITIONS, RunState

__all__ = [
    "BUSY_TIMEOUT_S",
    "DEVICE_KINDS",
    "DuplicateReading",
    "FINAL_STATES",
    "InvalidInput",
    "NotFound",
    "SCHEMA_VERSION",
    "STATES",
    "StateError",
    "Store",
    "StoreError",
    "TRANSITIONS",
]

SCHEMA_VERSION = 2

#: Kinds of registered device: a port URL pyserial opens, or a simulator the service launches.
DEVICE_KINDS = ("port", "simulator")

#: Seconds a writer waits for another writer (thread or process) before giving up.
BUSY_TIMEOUT_S = 30.0

#: Run states, as stored (:class:`~gonio.acquisition.states.RunState`).
STATES = tuple(RunState)

_READING_COLUMNS = ("id", "run_id", "entry", "cell", "la", "le", "sa", "se", "r", "g", "b", "dark", "full_well",
                    "exposure_ms", "gain", "flags", "time", "reflectance_r", "reflectance_g", "reflectance_b")

_DEVICES_SCHEMA = """
CREATE TABLE devices (
    id INTEGER PRIMARY KEY,
    created REAL NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('port', 'simulator')),
    spec TEXT NOT NULL
);
"""

#: ``version -> script`` that migrates a file of that version to the next one.
_MIGRATIONS = {1: _DEVICES_SCHEMA}

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE plans (
    id INTEGER PRIMARY KEY,
    created REAL NOT NULL,
    json TEXT NOT NULL
);
CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    plan_id INTEGER NOT NULL REFERENCES plans(id),
    device TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('created', 'running', 'paused', 'completed', 'aborted', 'failed',
                                         'interrupted')),
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    reason TEXT,
    reference TEXT,
    options TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE readings (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    entry INTEGER NOT NULL,
    cell INTEGER NOT NULL,
    la REAL NOT NULL, le REAL NOT NULL, sa REAL NOT NULL, se REAL NOT NULL,
    r REAL NOT NULL, g REAL NOT NULL, b REAL NOT NULL,
    dark REAL NOT NULL,
    full_well REAL NOT NULL,
    exposure_ms REAL NOT NULL,
    gain INTEGER NOT NULL,
    flags INTEGER NOT NULL,
    time REAL NOT NULL,
    reflectance_r REAL, reflectance_g REAL, reflectance_b REAL,
    UNIQUE (run_id, entry)
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    run_id INTEGER REFERENCES runs(id),
    time REAL NOT NULL,
    kind TEXT NOT NULL,
    data TEXT
);
CREATE INDEX events_run ON events(run_id, id);
CREATE TABLE calibrations (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    time REAL NOT NULL,
    exposure_ms REAL NOT NULL,
    gain INTEGER NOT NULL,
    ref_r REAL NOT NULL, ref_g REAL NOT NULL, ref_b REAL NOT NULL,
    dark REAL NOT NULL
);
CREATE INDEX calibrations_run ON calibrations(run_id, id);
""" + _DEVICES_SCHEMA


_INSERT_READING = (
    "INSERT INTO readings (run_id, entry, cell, la, le, sa, se, r, g, b, dark, full_well, exposure_ms, "
    "gain, flags, time, reflectance_r, reflectance_g, reflectance_b) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")


class StoreError(GonioError):
    """Something the store cannot do: a file that is not a store (or of a newer schema), a closed store, ..."""


class NotFound(StoreError, KeyError):
    """No plan or run with that id; the message names the kind and the id."""

    def __str__(self):  # KeyError would show the message in quotes
        return str(self.args[0]) if self.args else ""


class DuplicateReading(StoreError):
    """A second reading for a ``(run, entry)`` that has one; the first is kept.

    ``run_id``, ``entry`` and ``existing_id`` (the stored reading's id) say which.
    """

    def __init__(self, run_id, entry, existing_id):
        self.run_id, self.entry, self.existing_id = run_id, entry, existing_id
        super().__init__(f"run {run_id} already has reading {existing_id} for entry {entry}; "
                         "a plan entry is measured once (the first reading is kept)")


class InvalidInput(StoreError, ValueError):
    """A value the store refuses (wrong type, NaN, out of range); the message names the argument."""


class StateError(StoreError):
    """A run state change (or a reading) that the run's present state does not allow."""


# --------------------------------------------------------------------------- argument checks


def _finite(value, name, minimum=None, positive=False):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidInput(f"{name} must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InvalidInput(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise InvalidInput(f"{name} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise InvalidInput(f"{name} must be >= {minimum:g}, got {value!r}")
    return value


def _integer(value, name, minimum=None):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InvalidInput(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise InvalidInput(f"{name} must be an integer >= {minimum}, got {value}")
    if value > 2 ** 63 - 1:
        raise InvalidInput(f"{name} {value} is too large (at most 2**63 - 1)")
    return value


def _vector(value, name, size):
    try:
        items = list(value)
    except TypeError:
        raise InvalidInput(f"{name} must be {size} numbers, got {type(value).__name__} {value!r}") from None
    if len(items) != size:
        raise InvalidInput(f"{name} must be {size} numbers, got {len(items)}: {items!r}")
    return [_finite(v, f"{name}[{i}]") for i, v in enumerate(items)]


def _text(value, name, optional=False):
    if value is None and optional:
        return None
    if not isinstance(value, str) or (not optional and not value.strip()):
        raise InvalidInput(f"{name} must be {'a string or None' if optional else 'a non-empty string'}, "
                           f"got {value!r}")
    return value


def _json_text(value, name, require_object=False):
    if require_object and not isinstance(value, dict):
        raise InvalidInput(f"{name} must be a JSON object (dict), got {type(value).__name__}")
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as error:
        raise InvalidInput(f"{name} must be JSON-serialisable without NaN/inf: {error}") from None


def _row_id(value, name):
    return _integer(value, name, minimum=1)


# --------------------------------------------------------------------------- the store


class Store:
    """The sample store in the SQLite file ``path`` (created with the schema if new).

    Use as a context manager or call :meth:`close`.  Raises
    :class:`StoreError` if the file is not a gonio store, or was written with
    a newer schema than :data:`SCHEMA_VERSION`.
    """

    def __init__(self, path):
        self.path = Path(path)
        self._local = threading.local()
        self._lock = threading.Lock()
        self._connections = []  # (weakref to the thread, connection)
        self._closed = False
        self._plan_entries = {}  # plan id -> {entry: cell}
        self._run_plans = {}  # run id -> plan id
        if self.path.is_dir():
            raise StoreError(f"store {self.path}: is a folder; give a file name")
        if not self.path.parent.is_dir():
            raise StoreError(f"store {self.path}: folder {self.path.parent} does not exist")
        try:
            self._initialise()
        except BaseException:
            self.close()
            raise

    # -- connections ----------------------------------------------------------

    def _connect(self):
        try:
            conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                   check_same_thread=False)  # only close() touches it from another thread
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.DatabaseError as error:
            raise StoreError(f"store {self.path}: not a gonio store (SQLite: {error})") from None
        if str(mode).lower() != "wal":
            conn.close()
            raise StoreError(f"store {self.path}: SQLite refused WAL mode (journal_mode {mode}); "
                             "is the file on a network share?")
        return conn

    def _conn(self):
        if self._closed:
            raise StoreError(f"store {self.path} is closed")
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._connect()
            with self._lock:
                if self._closed:
                    conn.close()
                    raise StoreError(f"store {self.path} is closed")
                alive = []
                for ref, other in self._connections:  # close the connections of threads that ended
                    thread = ref()
                    if thread is None or not thread.is_alive():
                        other.close()
                    else:
                        alive.append((ref, other))
                alive.append((weakref.ref(threading.current_thread()), conn))
                self._connections = alive
            self._local.conn = conn
        return conn

    def _write(self):
        """A write transaction (``BEGIN IMMEDIATE``: takes the write lock at once, waiting up to the busy timeout)."""
        return _Transaction(self._conn(), "BEGIN IMMEDIATE")

    def _read(self):
        """A read transaction: one consistent snapshot for several SELECTs."""
        return _Transaction(self._conn(), "BEGIN")

    def _initialise(self):
        with self._write() as conn:
            tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if not tables:
                conn.executescript_in_transaction(_SCHEMA)
                conn.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
                return
            if "meta" not in tables:
                raise StoreError(f"store {self.path}: an SQLite file without gonio's meta table; not a gonio store")
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            try:
                version = int(row[0])
            except (TypeError, ValueError):
                raise StoreError(f"store {self.path}: no valid schema_version in its meta table "
                                 f"({row[0] if row else 'missing'!r}); not a gonio store") from None
            if version > SCHEMA_VERSION:
                raise StoreError(f"store {self.path} has schema version {version}, newer than the version "
                                 f"{SCHEMA_VERSION} this gonio reads; upgrade gonio")
            if version < 1:
                raise StoreError(f"store {self.path}: schema version {version} is not one gonio wrote")
            while version < SCHEMA_VERSION:  # in the same transaction: all steps or none
                conn.executescript_in_transaction(_MIGRATIONS[version])
                version += 1
                conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))

    def schema_version(self) -> int:
        """The schema version recorded in the file."""
        return int(self._conn().execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])

    def journal_mode(self) -> str:
        """SQLite's journal mode of this store (``"wal"``)."""
        return self._conn().execute("PRAGMA journal_mode").fetchone()[0]

    def close(self):
        """Close every connection this store opened (any thread's); further calls raise StoreError."""
        with self._lock:
            self._closed = True
            connections, self._connections = self._connections, []
        for _, conn in connections:
            try:
                conn.close()
            except sqlite3.Error:  # pragma: no cover
                pass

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
        plan_id = _row_id(plan_id, "plan id")
        row = self._conn().execute("SELECT json FROM plans WHERE id = ?", (plan_id,)).fetchone()
        if row is None:
            raise NotFound(f"no plan with id {plan_id}")
        return json.loads(row[0])

    def list_plans(self) -> list[dict]:
        """``[{"id", "created", "entries"}]`` of every stored plan, by id."""
        rows = self._conn().execute("SELECT id, created, json FROM plans ORDER BY id").fetchall()
        return [{"id": r[0], "created": r[1], "entries": len(json.loads(r[2])["entries"])} for r in rows]

    def _entries_of_plan(self, plan_id):
        entries = self._plan_entries.get(plan_id)
        if entries is None:
            data = self.get_plan(plan_id)
            entries = {int(e["entry"]): int(e["cell"]) for e in data["entries"]}
            self._plan_entries[plan_id] = entries
        return entries

    # -- devices --------------------------------------------------------------

    def add_device(self, kind, spec) -> int:
        """Register a device and return its id.

        ``kind`` is one of :data:`DEVICE_KINDS`; ``spec`` a JSON object: for
        ``"port"`` at least ``{"url": "socket://HOST:PORT" | "/dev/ttyUSB0" | ...}``,
        for ``"simulator"`` at least ``{"material": NAME | PATH}`` (the
        service adds its launch options).  Raises :class:`InvalidInput`.
        """
        if kind not in DEVICE_KINDS:
            raise InvalidInput(f"device kind {kind!r} is not one of {', '.join(DEVICE_KINDS)}")
        text = _json_text(spec, "device spec", require_object=True)
        required = "url" if kind == "port" else "material"
        _text(spec.get(required), f"device spec {required!r}")
        with self._write() as conn:
            cursor = conn.execute("INSERT INTO devices (created, kind, spec) VALUES (?, ?, ?)",
                                  (_time.time(), kind, text))
            return cursor.lastrowid

    @staticmethod
    def _device_dict(row):
        return {"id": row[0], "created": row[1], "kind": row[2], "spec": json.loads(row[3])}

    def get_device(self, device_id) -> dict:
        """Device ``device_id`` as ``{"id", "created", "kind", "spec"}``; :class:`NotFound` if there is none."""
        device_id = _row_id(device_id, "device id")
        row = self._conn().execute("SELECT id, created, kind, spec FROM devices WHERE id = ?",
                                   (device_id,)).fetchone()
        if row is None:
            raise NotFound(f"no device with id {device_id}")
        return self._device_dict(row)

    def list_devices(self) -> list[dict]:
        """Every registered device (as :meth:`get_device`), by id."""
        rows = self._conn().execute("SELECT id, created, kind, spec FROM devices ORDER BY id").fetchall()
        return [self._device_dict(row) for row in rows]

    # -- runs -----------------------------------------------------------------

    def create_run(self, plan_id, device, reference=None, options=None) -> int:
        """A new run of plan ``plan_id`` in state ``"created"``; returns its id.

        ``device`` is the port URL (``socket://host:port``, ``/dev/ttyUSB0``) or
        ``"sim:<material>"``; ``reference`` the path or built-in name of a
        ground-truth table to score against (optional); ``options`` a JSON
        object of the engine's settings (exposure, ...).
        """
        plan_id = _row_id(plan_id, "plan id")
        device = _text(device, "device")
        reference = _text(reference, "reference", optional=True)
        options_text = _json_text({} if options is None else options, "options", require_object=True)
        with self._write() as conn:
            if conn.execute("SELECT 1 FROM plans WHERE id = ?", (plan_id,)).fetchone() is None:
                raise NotFound(f"no plan with id {plan_id}")
            cursor = conn.execute(
                "INSERT INTO runs (plan_id, device, state, created, reference, options) VALUES (?, ?, ?, ?, ?, ?)",
                (plan_id, device, "created", _time.time(), reference, options_text))
            run_id = cursor.lastrowid
            conn.execute("INSERT INTO events (run_id, time, kind, data) VALUES (?, ?, 'state', ?)",
                         (run_id, _time.time(), json.dumps({"state": "created", "previous": None, "reason": None})))
        self._run_plans[run_id] = plan_id
        return run_id

    @staticmethod
    def _run_dict(row, readings, planned):
        keys = ("id", "plan_id", "device", "state", "created", "started", "finished", "reason", "reference",
                "options")
        run = dict(zip(keys, row))
        run["options"] = json.loads(run["options"]) if run["options"] else {}
        run["readings"] = int(readings)
        run["planned"] = planned
        return run

    _RUN_SELECT = ("SELECT r.id, r.plan_id, r.device, r.state, r.created, r.started, r.finished, r.reason, "
                   "r.reference, r.options, (SELECT COUNT(*) FROM readings WHERE run_id = r.id) FROM runs r")

    def get_run(self, run_id) -> dict:
        """Run ``run_id`` as a dict: id, plan_id, device, state, created, started, finished, reason,
        reference, options (dict), ``readings`` (readings done) and ``planned`` (entries in its plan).
        :class:`NotFound` if there is none."""
        run_id = _row_id(run_id, "run id")
        row = self._conn().execute(self._RUN_SELECT + " WHERE r.id = ?", (run_id,)).fetchone()
        if row is None:
            raise NotFound(f"no run with id {run_id}")
        return self._run_dict(row[:10], row[10], len(self._entries_of_plan(row[1])))

    def list_runs(self) -> list[dict]:
        """Every run (as :meth:`get_run`), by id."""
        rows = self._conn().execute(self._RUN_SELECT + " ORDER BY r.id").fetchall()
        return [self._run_dict(row[:10], row[10], len(self._entries_of_plan(row[1]))) for row in rows]

    def _plan_of_run(self, conn, run_id):
        plan_id = self._run_plans.get(run_id)
        if plan_id is None:
            row = conn.execute("SELECT plan_id FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFound(f"no run with id {run_id}")
            plan_id = self._run_plans[run_id] = row[0]
        return plan_id

    def _check_run(self, run_id):
        run_id = _row_id(run_id, "run id")
        self._plan_of_run(self._conn(), run_id)
        return run_id

    def set_state(self, run_id, state, reason=None):
        """Change run ``run_id`` to ``state`` (one of :data:`STATES`), with an optional ``reason`` text.

        Allowed changes are :data:`TRANSITIONS` (and the present state again,
        which only updates the reason); others raise :class:`StateError`.
        ``started`` is set the first time a run becomes ``running``;
        ``finished`` when it becomes completed, aborted or failed (and
        cleared when a failed run runs again).
        Records an event ``{"state", "previous", "reason"}`` of kind ``"state"``.
        """
        run_id = _row_id(run_id, "run id")
        if state not in STATES:
            raise InvalidInput(f"state {state!r} is not a run state; accepted: {', '.join(STATES)}")
        reason = _text(reason, "reason", optional=True)
        now = _time.time()
        with self._write() as conn:
            row = conn.execute("SELECT state FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFound(f"no run with id {run_id}")
            previous = row[0]
            if state != previous and state not in TRANSITIONS[previous]:
                allowed = ", ".join(TRANSITIONS[previous]) or "none, it is final"
                raise StateError(f"run {run_id} is {previous}; it cannot become {state} (allowed: {allowed})")
            conn.execute(
                "UPDATE runs SET state = ?, reason = COALESCE(?, reason), "
                "started = CASE WHEN ? = 'running' AND started IS NULL THEN ? ELSE started END, "
                "finished = CASE WHEN ? IN ('completed', 'aborted', 'failed') THEN COALESCE(finished, ?) "
                "WHEN ? = 'running' THEN NULL ELSE finished END WHERE id = ?",
                (state, reason, state, now, state, now, state, run_id))
            conn.execute("INSERT INTO events (run_id, time, kind, data) VALUES (?, ?, 'state', ?)",
                         (run_id, now, json.dumps({"state": state, "previous": previous, "reason": reason})))

    def mark_interrupted(self) -> list[int]:
        """At service start: every run left ``running`` (the service died) becomes ``interrupted``.

        Returns their ids.  Paused runs stay paused.
        """
        now = _time.time()
        with self._write() as conn:
            ids = [row[0] for row in conn.execute("SELECT id FROM runs WHERE state = 'running' ORDER BY id")]
            reason = "the service stopped while the run was running"
            for run_id in ids:
                conn.execute("UPDATE runs SET state = 'interrupted', reason = ? WHERE id = ?", (reason, run_id))
                conn.execute("INSERT INTO events (run_id, time, kind, data) VALUES (?, ?, 'state', ?)",
                             (run_id, now, json.dumps({"state": "interrupted", "previous": "running",
                                                       "reason": reason})))
        return ids

    # -- readings -------------------------------------------------------------

    def add_reading(self, run_id, entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain, flags, time,
                    reflectance=None) -> int:
        """Store one reading of plan entry ``entry`` (cell ``cell``) of run ``run_id``; returns its id.

        Committed to disk when this returns.  ``pose_deg``: the four arm
        angles in degrees; ``counts``: raw (r, g, b); ``dark``,
        ``full_well``: counts; ``exposure_ms`` > 0; ``gain`` >= 1; ``flags``
        the reply's status flags (int); ``time`` Unix seconds;
        ``reflectance``: calibrated (r, g, b) or None.  Every number must be
        finite.  Raises :class:`NotFound` (run), :class:`InvalidInput`
        (a bad value, an entry not in the run's plan, a cell that is not the
        entry's), :class:`StateError` (the run is not running or paused) and
        :class:`DuplicateReading` (the entry has a reading; it is kept).
        """
        row = self._reading_row(run_id, entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain,
                                flags, time, reflectance)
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
        run id (``reflectance`` last, or left out).  All are validated
        before any is written, and all are committed to disk together when
        this returns: one disk flush for the lot, which is what lets a run
        store readings as fast as the rig takes them.  An entry that already
        has a reading is skipped and its id is ``None`` (the stored reading
        is kept), so a batch retried after a crash does not fail; every
        other error is raised as by :meth:`add_reading` and stores nothing.
        """
        rows = [self._reading_row(run_id, *reading) for reading in readings]
        if not rows:
            return []
        ids = []
        with self._write() as conn:
            self._check_accepting(conn, rows[0][0])
            for row in rows:
                existing = conn.execute("SELECT id FROM readings WHERE run_id = ? AND entry = ?",
                                        (row[0], row[1])).fetchone()
                ids.append(None if existing is not None else conn.execute(_INSERT_READING, row).lastrowid)
        return ids

    def _reading_row(self, run_id, entry, cell, pose_deg, counts, dark, full_well, exposure_ms, gain, flags, time,
                     reflectance=None):
        """The validated values of one reading, in the column order of :data:`_INSERT_READING`."""
        run_id = _row_id(run_id, "run id")
        entry = _integer(entry, "entry", minimum=0)
        cell = _integer(cell, "cell", minimum=0)
        pose = _vector(pose_deg, "pose_deg", 4)
        rgb = _vector(counts, "counts", 3)
        dark = _finite(dark, "dark")
        full_well = _finite(full_well, "full_well", positive=True)
        exposure_ms = _finite(exposure_ms, "exposure_ms", positive=True)
        gain = _integer(gain, "gain", minimum=1)
        flags = _integer(int(flags) if isinstance(flags, enum.IntFlag) else flags, "flags", minimum=0)
        time = _finite(time, "time")
        rho = [None, None, None] if reflectance is None else _vector(reflectance, "reflectance", 3)
        entries = self._entries_of_plan(self._plan_of_run(self._conn(), run_id))
        if entry not in entries:
            raise InvalidInput(f"entry {entry} is not in the plan of run {run_id}")
        if entries[entry] != cell:
            raise InvalidInput(f"entry {entry} of run {run_id}'s plan is cell {entries[entry]}, not cell {cell}")
        return (run_id, entry, cell, *pose, *rgb, dark, full_well, exposure_ms, gain, flags, time, *rho)

    @staticmethod
    def _check_accepting(conn, run_id):
        state = conn.execute("SELECT state FROM runs WHERE id = ?", (run_id,)).fetchone()[0]
        if state not in READING_STATES:
            raise StateError(f"run {run_id} is {state}; readings are accepted while it is "
                             f"{' or '.join(READING_STATES)}")

    def measured_entries(self, run_id) -> set[int]:
        """Entry numbers of run ``run_id`` that have a reading (what a resumed run skips)."""
        run_id = self._check_run(run_id)
        rows = self._conn().execute("SELECT entry FROM readings WHERE run_id = ?", (run_id,))
        return {row[0] for row in rows}

    def reading_count(self, run_id) -> int:
        """Number of readings of run ``run_id``."""
        run_id = self._check_run(run_id)
        return self._conn().execute("SELECT COUNT(*) FROM readings WHERE run_id = ?", (run_id,)).fetchone()[0]

    @staticmethod
    def _reading_dict(row):
        r = dict(zip(_READING_COLUMNS, row))
        rho = [r.pop("reflectance_r"), r.pop("reflectance_g"), r.pop("reflectance_b")]
        return {
            "id": r["id"], "run_id": r["run_id"], "entry": r["entry"], "cell": r["cell"],
            "pose_deg": [r["la"], r["le"], r["sa"], r["se"]], "counts": [r["r"], r["g"], r["b"]],
            "dark": r["dark"], "full_well": r["full_well"], "exposure_ms": r["exposure_ms"], "gain": r["gain"],
            "flags": r["flags"], "time": r["time"], "reflectance": None if rho[0] is None else rho,
        }

    def readings(self, run_id, after=0, limit=1000) -> list[dict]:
        """Up to ``limit`` (1..100000) readings of run ``run_id`` with id > ``after``, by id.

        Page with ``after = last["id"]``.  Each is a dict: id, run_id, entry,
        cell, pose_deg [4], counts [3], dark, full_well, exposure_ms, gain,
        flags, time, reflectance [3] or None.
        """
        run_id = self._check_run(run_id)
        after = _integer(after, "after", minimum=0)
        limit = _integer(limit, "limit", minimum=1)
        if limit > 100_000:
            raise InvalidInput(f"limit must be at most 100000, got {limit}")
        rows = self._conn().execute(
            f"SELECT {', '.join(_READING_COLUMNS)} FROM readings WHERE run_id = ? AND id > ? ORDER BY id LIMIT ?",
            (run_id, after, limit)).fetchall()
        return [self._reading_dict(row) for row in rows]

    def reading_arrays(self, run_id) -> dict:
        """Every reading of run ``run_id`` as numpy arrays, in measurement (id) order, for the reconstructor.

        Keys: ``ids``, ``entries``, ``cells`` (int64 ``(n,)``), ``pose_deg``
        ``(n, 4)``, ``counts`` ``(n, 3)``, ``dark``, ``full_well``,
        ``exposure_ms``, ``time`` (float ``(n,)``), ``gain``, ``flags``
        (int64 ``(n,)``), ``reflectance`` ``(n, 3)`` (NaN where not
        calibrated).  A cell a plan measures twice appears twice; average
        before reconstructing.
        """
        run_id = self._check_run(run_id)
        rows = self._conn().execute(
            f"SELECT {', '.join(_READING_COLUMNS)} FROM readings WHERE run_id = ? ORDER BY id", (run_id,)).fetchall()
        return _arrays(rows)

    # -- calibrations -----------------------------------------------------------

    def add_calibration(self, run_id, exposure_ms, gain, ref, dark, time=None) -> int:
        """Store a white-reference calibration of run ``run_id`` (``ref``: raw r, g, b counts); returns its id."""
        run_id = self._check_run(run_id)
        exposure_ms = _finite(exposure_ms, "exposure_ms", positive=True)
        gain = _integer(gain, "gain", minimum=1)
        ref = _vector(ref, "ref", 3)
        dark = _finite(dark, "dark")
        time = _time.time() if time is None else _finite(time, "time")
        with self._write() as conn:
            cursor = conn.execute(
                "INSERT INTO calibrations (run_id, time, exposure_ms, gain, ref_r, ref_g, ref_b, dark) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (run_id, time, exposure_ms, gain, *ref, dark))
            return cursor.lastrowid

    def latest_calibration(self, run_id) -> dict | None:
        """The last calibration of run ``run_id``, or None.

        ``{"id", "run_id", "time", "exposure_ms", "gain", "ref": [r, g, b], "dark"}``.
        """
        run_id = self._check_run(run_id)
        row = self._conn().execute(
            "SELECT id, run_id, time, exposure_ms, gain, ref_r, ref_g, ref_b, dark FROM calibrations "
            "WHERE run_id = ? ORDER BY id DESC LIMIT 1", (run_id,)).fetchone()
        if row is None:
            return None
        return {"id": row[0], "run_id": row[1], "time": row[2], "exposure_ms": row[3], "gain": row[4],
                "ref": [row[5], row[6], row[7]], "dark": row[8]}

    # -- events -----------------------------------------------------------------

    def add_event(self, run_id, kind, data=None) -> int:
        """Record an event (``kind``: short text such as ``"progress"``, ``data``: JSON value) of a run, or of
        the service when ``run_id`` is None; returns its id."""
        if run_id is not None:
            run_id = self._check_run(run_id)
        kind = _text(kind, "kind")
        text = None if data is None else _json_text(data, "data")
        with self._write() as conn:
            cursor = conn.execute("INSERT INTO events (run_id, time, kind, data) VALUES (?, ?, ?, ?)",
                                  (run_id, _time.time(), kind, text))
            return cursor.lastrowid

    def last_event_id(self) -> int:
        """The newest event's id (ids are one sequence over every run); 0 when there is none."""
        row = self._conn().execute("SELECT MAX(id) FROM events").fetchone()
        return int(row[0] or 0)

    def events(self, run_id=None, after=0, limit=1000) -> list[dict]:
        """Up to ``limit`` events with id > ``after``, by id: of run ``run_id``, or of everything when None.

        Each is ``{"id", "run_id", "time", "kind", "data"}``.
        """
        after = _integer(after, "after", minimum=0)
        limit = _integer(limit, "limit", minimum=1)
        if limit > 100_000:
            raise InvalidInput(f"limit must be at most 100000, got {limit}")
        if run_id is None:
            rows = self._conn().execute("SELECT id, run_id, time, kind, data FROM events WHERE id > ? "
                                        "ORDER BY id LIMIT ?", (after, limit)).fetchall()
        else:
            run_id = self._check_run(run_id)
            rows = self._conn().execute("SELECT id, run_id, time, kind, data FROM events WHERE run_id = ? AND id > ? "
                                        "ORDER BY id LIMIT ?", (run_id, after, limit)).fetchall()
        return [{"id": r[0], "run_id": r[1], "time": r[2], "kind": r[3],
                 "data": None if r[4] is None else json.loads(r[4])} for r in rows]

    # -- export -------------------------------------------------------------------

    def _export_rows(self, run_id):
        run_id = self._check_run(run_id)
        with self._read() as conn:
            rows = conn.execute(f"SELECT {', '.join(_READING_COLUMNS)} FROM readings WHERE run_id = ? ORDER BY id",
                                (run_id,)).fetchall()
            plan_id = conn.execute("SELECT plan_id FROM runs WHERE id = ?", (run_id,)).fetchone()[0]
        return run_id, plan_id, rows

    def export_csv(self, run_id, path):
        """Write run ``run_id``'s readings to a CSV file (atomically), one row per reading in id order.

        Columns: ``id, run_id, entry, cell, la, le, sa, se`` (degrees), ``r, g, b`` (raw counts), ``dark,
        full_well, exposure_ms, gain, flags, time, reflectance_r, reflectance_g, reflectance_b`` (empty when
        not calibrated); numbers written exactly (shortest round-tripping text).
        """
        _, _, rows = self._export_rows(run_id)
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(_READING_COLUMNS)
        for row in rows:
            writer.writerow(["" if v is None else repr(v) if isinstance(v, float) else v for v in row])
        write_atomic(path, buffer.getvalue())

    def export_npz(self, run_id, path):
        """Write run ``run_id``'s readings to a NumPy ``.npz`` file (atomically).

        Arrays as :meth:`reading_arrays`, plus ``run_id`` and ``plan_id`` (0-d).
        """
        run_id, plan_id, rows = self._export_rows(run_id)
        arrays = _arrays(rows)
        arrays["run_id"] = np.array(run_id)
        arrays["plan_id"] = np.array(plan_id)
        write_atomic(path, lambda f: np.savez(f, **arrays))


def _arrays(rows):
    """Reading rows (``_READING_COLUMNS``) as the arrays of :meth:`Store.reading_arrays`."""
    columns = dict(zip(_READING_COLUMNS, zip(*rows))) if rows else {name: () for name in _READING_COLUMNS}

    def ints(name):
        return np.array(columns[name], dtype=np.int64).reshape(-1)

    def floats(*names):
        data = [[np.nan if v is None else v for v in columns[name]] for name in names]
        array = np.array(data, dtype=float).reshape(len(names), -1).T
        return array[:, 0].copy() if len(names) == 1 else np.ascontiguousarray(array)

    return {
        "ids": ints("id"), "entries": ints("entry"), "cells": ints("cell"),
        "pose_deg": floats("la", "le", "sa", "se"), "counts": floats("r", "g", "b"),
        "dark": floats("dark"), "full_well": floats("full_well"), "exposure_ms": floats("exposure_ms"),
        "gain": ints("gain"), "flags": ints("flags"), "time": floats("time"),
        "reflectance": floats("reflectance_r", "reflectance_g", "reflectance_b"),
    }


class _Transaction:
    """``with`` block around one SQLite transaction on an autocommit connection: COMMIT, or ROLLBACK on error."""

    def __init__(self, conn, begin):
        self.conn = conn
        self.begin = begin

    def __enter__(self):
        self.conn.execute(self.begin)
        return _TransactionConnection(self.conn)

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.conn.execute("COMMIT")
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
        else:
            try:
                self.conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
        return False


class _TransactionConnection:
    """The connection inside a transaction: ``execute`` and a schema script without an implicit COMMIT."""

    def __init__(self, conn):
        self._conn = conn

    def execute(self, *args):
        return self._conn.execute(*args)

    def executescript_in_transaction(self, script):
        # sqlite3's executescript() commits first; run the statements one by one inside our transaction.
        for statement in script.split(";"):
            if statement.strip():
                self._conn.execute(statement)
