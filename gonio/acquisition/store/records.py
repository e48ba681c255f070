"""The store's smaller tables -- devices, calibrations, events -- as parts of :class:`~.store.Store`.

Each class here is a mixin that :class:`~.store.Store` inherits: it uses the
store's ``_write()`` transactions, ``_conn()`` connection and ``_check_run()``
and adds the queries and writes of one table, so the store class itself
keeps plans, runs and readings.  Use them through a ``Store``::

    store.add_device(DeviceKind.PORT, {"url": "socket://127.0.0.1:7777"})
    store.add_calibration(run_id, exposure_ms=10.0, gain=1, ref=(50100, 50100, 50100), dark=100.0)
    store.events(run_id, after=last_seen)
"""

from __future__ import annotations

import time as _time

from . import checks, rows
from .errors import InvalidInput, NotFound
from .schema import DeviceKind

__all__ = ["CalibrationRecords", "DeviceRecords", "EventRecords", "INSERT_EVENT"]

INSERT_EVENT = "INSERT INTO events (run_id, time, kind, data) VALUES (?, ?, ?, ?)"
_SELECT_DEVICES = f"SELECT {', '.join(rows.DEVICE_COLUMNS)} FROM devices"
_SELECT_EVENTS = f"SELECT {', '.join(rows.EVENT_COLUMNS)} FROM events"


class DeviceRecords:
    """The ``devices`` table: the rigs a service has registered."""

    def add_device(self, kind, spec) -> int:
        """Register a device and return its id.

        ``kind`` is a :class:`~gonio.acquisition.store.schema.DeviceKind`; ``spec`` a JSON object: for
        ``"port"`` at least ``{"url": "socket://HOST:PORT" | "/dev/ttyUSB0" | ...}``,
        for ``"simulator"`` at least ``{"material": NAME | PATH}`` (the
        service adds its launch options).  Raises :class:`InvalidInput`.
        """
        if kind not in tuple(DeviceKind):
            raise InvalidInput(f"device kind {kind!r} is not one of {', '.join(DeviceKind)}")
        kind = DeviceKind(kind)
        text = checks.json_text(spec, "device spec", require_object=True)
        required = "url" if kind == DeviceKind.PORT else "material"
        checks.text(spec.get(required), f"device spec {required!r}")
        with self._write() as conn:
            cursor = conn.execute("INSERT INTO devices (created, kind, spec) VALUES (?, ?, ?)",
                                  (_time.time(), kind, text))
            return cursor.lastrowid

    def get_device(self, device_id) -> dict:
        """Device ``device_id`` as ``{"id", "created", "kind", "spec"}``; :class:`NotFound` if there is none."""
        device_id = checks.row_id(device_id, "device id")
        row = self._conn().execute(_SELECT_DEVICES + " WHERE id = ?", (device_id,)).fetchone()
        if row is None:
            raise NotFound(f"no device with id {device_id}")
        return rows.device_dict(row)

    def list_devices(self) -> list[dict]:
        """Every registered device (as :meth:`get_device`), by id."""
        found = self._conn().execute(_SELECT_DEVICES + " ORDER BY id").fetchall()
        return [rows.device_dict(row) for row in found]


class CalibrationRecords:
    """The ``calibrations`` table: a run's white-reference readings."""

    def add_calibration(self, run_id, exposure_ms, gain, ref, dark, time=None) -> int:
        """Store a white-reference calibration of run ``run_id`` (``ref``: raw r, g, b counts); returns its id."""
        run_id = self._check_run(run_id)
        exposure_ms = checks.finite(exposure_ms, "exposure_ms", positive=True)
        gain = checks.integer(gain, "gain", minimum=1)
        ref = checks.vector(ref, "ref", 3)
        dark = checks.finite(dark, "dark")
        time = _time.time() if time is None else checks.finite(time, "time")
        with self._write() as conn:
            cursor = conn.execute(
                "INSERT INTO calibrations (run_id, time, exposure_ms, gain, ref_r, ref_g, ref_b, dark) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (run_id, time, exposure_ms, gain, *ref, dark))
            return cursor.lastrowid

    def calibrations(self, run_id) -> list[dict]:
        """Every calibration of run ``run_id`` in id (time) order, as :meth:`latest_calibration` gives one."""
        run_id = self._check_run(run_id)
        found = self._conn().execute(
            f"SELECT {', '.join(rows.CALIBRATION_COLUMNS)} FROM calibrations WHERE run_id = ? ORDER BY id",
            (run_id,)).fetchall()
        return [rows.calibration_dict(row) for row in found]

    def latest_calibration(self, run_id) -> dict | None:
        """The last calibration of run ``run_id``, or None.

        ``{"id", "run_id", "time", "exposure_ms", "gain", "ref": [r, g, b], "dark"}``.
        """
        run_id = self._check_run(run_id)
        row = self._conn().execute(
            f"SELECT {', '.join(rows.CALIBRATION_COLUMNS)} FROM calibrations WHERE run_id = ? ORDER BY id DESC LIMIT 1",
            (run_id,)).fetchone()
        if row is None:
            return None
        return rows.calibration_dict(row)


class EventRecords:
    """The ``events`` table: one id sequence over every run (and the service's own events)."""

    def add_event(self, run_id, kind, data=None) -> int:
        """Record an event (``kind``: short text such as ``"progress"``, ``data``: JSON value) of a run, or of
        the service when ``run_id`` is None; returns its id."""
        if run_id is not None:
            run_id = self._check_run(run_id)
        kind = checks.text(kind, "kind")
        text = None if data is None else checks.json_text(data, "data")
        with self._write() as conn:
            cursor = conn.execute(INSERT_EVENT, (run_id, _time.time(), kind, text))
            return cursor.lastrowid

    def last_event_id(self) -> int:
        """The newest event's id (ids are one sequence over every run); 0 when there is none."""
        row = self._conn().execute("SELECT MAX(id) FROM events").fetchone()
        return int(row[0] or 0)

    def events(self, run_id=None, after=0, limit=1000) -> list[dict]:
        """Up to ``limit`` events with id > ``after``, by id: of run ``run_id``, or of everything when None.

        Each is ``{"id", "run_id", "time", "kind", "data"}``.
        """
        after, limit = checks.page(after, limit)
        if run_id is None:
            found = self._conn().execute(_SELECT_EVENTS + " WHERE id > ? ORDER BY id LIMIT ?",
                                         (after, limit)).fetchall()
        else:
            run_id = self._check_run(run_id)
            found = self._conn().execute(_SELECT_EVENTS + " WHERE run_id = ? AND id > ? ORDER BY id LIMIT ?",
                                        (run_id, after, limit)).fetchall()
        return [rows.event_dict(row) for row in found]
