"""The errors the sample store raises; every one is a :class:`StoreError`.

A caller that only knows the builtins still catches what it expects:
:class:`NotFound` is a ``KeyError``, :class:`InvalidInput` a ``ValueError``::

    from gonio.acquisition.store import NotFound, Store

    try:
        run = store.get_run(run_id)
    except NotFound as error:
        print(error)                 # "no run with id 7"
"""

from __future__ import annotations

from ...errors import GonioError

__all__ = ["DuplicateReading", "InvalidInput", "NotFound", "ReadOnlyStore", "StateError", "StoreError", "StoreLocked"]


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


class StoreLocked(StoreError):
    """Another process holds the store's writer lock: one writer process per store file.

    ``path`` is the store file, ``holder`` what the holder wrote into the lock
    file (``{"pid", "host", "argv", "started"}``), or None if it could not be read.
    """

    def __init__(self, message, path, holder):
        self.path, self.holder = path, holder
        super().__init__(message)


class ReadOnlyStore(StoreError):
    """A write asked of a store opened with ``read_only=True``; nothing was written."""
