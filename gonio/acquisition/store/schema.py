"""What a store file holds: its tables (schema version :data:`SCHEMA_VERSION`), and how a file is opened.

:func:`create_or_upgrade` is what a writer
:class:`~gonio.acquisition.store.Store` runs on a file when it opens it: a
new (empty) file gets the schema, an older gonio's file is migrated (all
steps in one transaction), and a file that is not a gonio store, or was
written by a newer gonio, is refused with a
:class:`~gonio.acquisition.store.StoreError`.  A read-only store runs
:func:`check_current` instead, which changes nothing and also refuses an
empty file and an older schema.

Schema (version :data:`SCHEMA_VERSION`, in table ``meta``)::

    meta(key TEXT PRIMARY KEY, value TEXT)                 -- schema_version
    plans(id INTEGER PRIMARY KEY, created REAL, json TEXT)  -- the plan file's structure
    runs(id INTEGER PRIMARY KEY, plan_id -> plans, device TEXT, state TEXT (a RunState),
         created REAL, started REAL, finished REAL, reason TEXT,
         reference TEXT, options TEXT)                     -- options: JSON object
    readings(id INTEGER PRIMARY KEY, run_id -> runs, entry INTEGER, cell INTEGER,
             la, le, sa, se REAL (degrees), r, g, b REAL (raw counts), dark REAL,
             full_well REAL, exposure_ms REAL, gain INTEGER, flags INTEGER, time REAL,
             reflectance_r, reflectance_g, reflectance_b REAL (NULL: not calibrated),
             sigma_r, sigma_g, sigma_b REAL (standard deviation of the reflectance;
                                             NULL: unknown or not calibrated),
             UNIQUE(run_id, entry))
    events(id INTEGER PRIMARY KEY, run_id -> runs (NULL: the service), time REAL,
           kind TEXT, data TEXT)                           -- data: JSON
    calibrations(id INTEGER PRIMARY KEY, run_id -> runs, time REAL, exposure_ms REAL,
                 gain INTEGER, ref_r, ref_g, ref_b REAL, dark REAL)
    devices(id INTEGER PRIMARY KEY, created REAL, kind TEXT (a DeviceKind),
            spec TEXT)                                     -- spec: JSON object (since version 2)

Version 2 added ``devices`` (the rigs a service has registered, so that a
restarted service knows them again); a version 1 file is migrated when it is
opened (the table is created, nothing else changes).  Version 3 added the
reflectance's standard deviation per channel (``readings.sigma_r``,
``sigma_g``, ``sigma_b``; docs/sensor.md); a version 2 file is migrated by
adding the columns, NULL (unknown) for the readings it holds.  Migrations
follow one another in the same transaction (a version 1 file goes to 3 whole
or not at all).

The ``CHECK`` constraints on ``runs.state`` and ``devices.kind`` list
:class:`~gonio.acquisition.states.RunState` and :class:`DeviceKind` as they
are at this version; a file keeps the list it was created with, so adding a
state or a kind needs a new schema version and a migration.
"""

from __future__ import annotations

import enum

from ..states import RunState
from .errors import StoreError

__all__ = ["DeviceKind", "SCHEMA", "SCHEMA_VERSION", "check_current", "create_or_upgrade", "schema_version"]

SCHEMA_VERSION = 3


class DeviceKind(enum.StrEnum):
    """Kinds of registered device (``devices.kind``)."""

    #: A port URL pyserial opens (``{"url": ...}``).
    PORT = "port"
    #: A simulator the service launches (``{"material": ...}``).
    SIMULATOR = "simulator"


def _one_of(vocabulary):
    """The SQL list of a StrEnum's values: ``'a', 'b'``."""
    return ", ".join(f"'{member.value}'" for member in vocabulary)


_DEVICES_SCHEMA = f"""
CREATE TABLE devices (
    id INTEGER PRIMARY KEY,
    created REAL NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ({_one_of(DeviceKind)})),
    spec TEXT NOT NULL
);
"""

#: The readings' reflectance standard deviations (version 3); ``ALTER TABLE`` appends them, as a new
#: file has them: after the reflectance.
_SIGMA_COLUMNS = """
ALTER TABLE readings ADD COLUMN sigma_r REAL;
ALTER TABLE readings ADD COLUMN sigma_g REAL;
ALTER TABLE readings ADD COLUMN sigma_b REAL;
"""

#: ``version -> script`` that migrates a file of that version to the next one.
_MIGRATIONS = {1: _DEVICES_SCHEMA, 2: _SIGMA_COLUMNS}

#: The tables of a new file.
SCHEMA = f"""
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
    state TEXT NOT NULL CHECK (state IN ({_one_of(RunState)})),
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    reason TEXT,
    reference TEXT,
    options TEXT NOT NULL DEFAULT '{{}}'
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
    sigma_r REAL, sigma_g REAL, sigma_b REAL,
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

_VERSION_QUERY = "SELECT value FROM meta WHERE key = 'schema_version'"


def _file_version(conn, path):
    """The schema version of the file behind ``conn``: None when it has no tables yet (a new file).

    Raises :class:`StoreError` for a file that is not a gonio store, or was
    written by a newer gonio.
    """
    tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if not tables:
        return None
    if "meta" not in tables:
        raise StoreError(f"store {path}: an SQLite file without gonio's meta table; not a gonio store")
    row = conn.execute(_VERSION_QUERY).fetchone()
    try:
        version = int(row[0])
    except (TypeError, ValueError):
        raise StoreError(f"store {path}: no valid schema_version in its meta table "
                         f"({row[0] if row else 'missing'!r}); not a gonio store") from None
    if version > SCHEMA_VERSION:
        raise StoreError(f"store {path} has schema version {version}, newer than the version "
                         f"{SCHEMA_VERSION} this gonio reads; upgrade gonio")
    if version < 1:
        raise StoreError(f"store {path}: schema version {version} is not one gonio wrote")
    return version


def create_or_upgrade(conn, path):
    """Give the file behind ``conn`` today's schema: create it, migrate it, or raise :class:`StoreError`.

    ``conn``: the connection inside a write transaction (``execute`` and
    ``executescript_in_transaction``, as the store's transactions give), so
    a migration is applied whole or not at all.  ``path`` names the file in
    the messages.
    """
    version = _file_version(conn, path)
    if version is None:
        conn.executescript_in_transaction(SCHEMA)
        conn.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        return
    while version < SCHEMA_VERSION:  # in the same transaction: all steps or none
        conn.executescript_in_transaction(_MIGRATIONS[version])
        version += 1
        conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))


def check_current(conn, path):
    """What a read-only store checks: the file behind ``conn`` is a gonio store of today's schema.

    A read-only store neither creates nor migrates a file, so an empty file
    and an older schema raise :class:`StoreError` too.
    """
    version = _file_version(conn, path)
    if version is None:
        raise StoreError(f"store {path}: an empty file, not a gonio store (a read-only store does not create one)")
    if version < SCHEMA_VERSION:
        raise StoreError(f"store {path} has schema version {version}, older than {SCHEMA_VERSION}; a read-only "
                         "store does not migrate it: open it once as a writer (Store(path)) to migrate it")


def schema_version(conn) -> int:
    """The schema version recorded in the (opened, checked) file behind ``conn``."""
    return int(conn.execute(_VERSION_QUERY).fetchone()[0])
