"""One writer process per store file: the writer lock beside it.

A writer :class:`~gonio.acquisition.store.Store` takes an exclusive
``flock`` on the file ``<store>-lock`` (next to SQLite's ``-wal`` and
``-shm``) and writes its owner into it as a small JSON object: ``pid``,
``host``, ``argv`` (the command line) and ``started`` (Unix seconds).
Another process asking for the lock is refused at once with
:class:`~gonio.acquisition.store.StoreLocked`, whose message names the
holder.  The kernel drops a flock when the process that took it ends,
however it ends (SIGKILL included), so a lock file a dead process left
behind never blocks: the next writer takes the lock over.

Within one process the lock is shared: each writer store of the same file
(however the path is spelled) holds one reference, and the lock is released
when the last of them is closed or garbage collected, or the process ends::

    lock = acquire("gonio.db")     # StoreLocked if another process holds it
    lock.check("gonio.db")         # StoreError in a process forked from the holder
    release(lock)                  # the last reference unlocks

A process forked from a holder (``os.fork``, ``multiprocessing``; not
``subprocess``, whose children get no copy) closes its copy of the lock file
at once, so the lock still ends with the process that took it, and the
writer stores the child inherited refuse to write.
"""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import socket
import sys
import threading
import time
from pathlib import Path

from .errors import StoreError, StoreLocked

__all__ = ["LOCK_SUFFIX", "WriterLock", "acquire", "lock_path", "read_holder", "release"]

#: What the writer lock file adds to the store file's name.
LOCK_SUFFIX = "-lock"

#: Seconds a refused writer waits for the holder's record (written right after the holder takes the lock).
_RECORD_WAIT_S = 0.5


def lock_path(store_path) -> Path:
    """The writer lock file of the store file ``store_path`` (beside the file a symbolic link points to)."""
    path = Path(store_path).resolve()
    return path.with_name(path.name + LOCK_SUFFIX)


class WriterLock:
    """This process's hold on the writer lock file ``path``, shared by its writer stores of that file."""

    def __init__(self, path, fd):
        self.path = path
        self.fd = fd
        self.pid = os.getpid()
        self.count = 1

    def check(self, store_path):
        """Raise :class:`StoreError` unless this process holds the lock (a forked child does not)."""
        if self.pid != os.getpid():
            raise StoreError(f"store {store_path} was opened as a writer by process {self.pid}; this process "
                             f"(pid {os.getpid()}, forked from it) does not hold its writer lock: open a Store "
                             "of its own")


_held: dict[Path, WriterLock] = {}
_registry = threading.Lock()


def acquire(store_path) -> WriterLock:
    """The writer lock of store file ``store_path``: this process's hold (shared), or a new one.

    Raises :class:`StoreLocked` at once if another process holds it, and
    :class:`StoreError` if the lock file cannot be opened or locked.
    """
    path = lock_path(store_path)
    with _registry:
        held = _held.get(path)
        if held is not None:
            held.count += 1
            return held
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as error:
            raise StoreError(f"store {store_path}: cannot open its writer lock {path} ({error.strerror}); "
                             "a read-only store needs none (Store(path, read_only=True))") from None
        try:
            _lock(fd, path, store_path)
            record = {"pid": os.getpid(), "host": socket.gethostname(), "argv": list(sys.argv),
                      "started": time.time()}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(record).encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        held = _held[path] = WriterLock(path, fd)
        return held


def _lock(fd, path, store_path):
    """``flock`` the lock file, or raise :class:`StoreLocked` naming the holder."""
    deadline = time.monotonic() + _RECORD_WAIT_S
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            holder = read_holder(path)
            if holder is not None or time.monotonic() >= deadline:
                raise StoreLocked(_locked_message(store_path, path, holder), store_path, holder) from None
            time.sleep(0.02)  # the holder has not written its record yet, or is letting go
        except OSError as error:
            raise StoreError(f"store {store_path}: cannot lock {path} ({error.strerror}); "
                             "is the folder on a file system without locks?") from None


def release(lock):
    """Let go of one reference to ``lock``; the last one unlocks (and empties) the lock file."""
    with _registry:
        if lock.pid != os.getpid() or lock.count <= 0:  # a forked child's copy is closed already
            return
        lock.count -= 1
        if lock.count:
            return
        _held.pop(lock.path, None)
        try:
            os.ftruncate(lock.fd, 0)  # no owner to name any more
        except OSError:  # pragma: no cover
            pass
        os.close(lock.fd)


def read_holder(path) -> dict | None:
    """The record in the lock file ``path`` (``{"pid", "host", "argv", "started"}``), or None if unreadable."""
    try:
        record = json.loads(Path(path).read_bytes())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("pid"), int):
        return None
    return record


def _command(argv) -> str:
    """A holder's command line as its user typed it (``gonio acquire ...``), at most 160 characters."""
    if not isinstance(argv, list) or not argv:
        return "command line unknown"
    first = Path(str(argv[0]))
    name = first.parent.name if first.name == "__main__.py" else "python -c" if argv[0] == "-c" else first.name
    text = " ".join([name, *(shlex.quote(str(a)) for a in argv[1:])])
    return text if len(text) <= 160 else text[:159] + "…"


def _since(started) -> str:
    """When a holder took the lock: the local time, with the date when it is not today."""
    if not isinstance(started, int | float):
        return "a time not recorded"
    then = time.localtime(started)
    same_day = time.strftime("%Y-%m-%d", then) == time.strftime("%Y-%m-%d")
    return time.strftime("%H:%M:%S" if same_day else "%Y-%m-%d %H:%M:%S", then)


def _locked_message(store_path, path, holder) -> str:
    if holder is None:
        who = f"another process (its record in {path} cannot be read)"
    else:
        host = holder.get("host")
        where = f" on {host}" if host and host != socket.gethostname() else ""
        who = f"pid {holder['pid']}{where} ({_command(holder.get('argv'))}) since {_since(holder.get('started'))}"
    return (f"store {store_path} is in use by {who}; one process writes a store at a time: stop that process, "
            "or open the store read-only (Store(path, read_only=True))")


def _forget_after_fork():
    """In a forked child: close the inherited lock files, so that the lock ends with the process that took it."""
    global _registry
    _registry = threading.Lock()  # another thread may have held it at the fork
    for held in _held.values():
        try:
            os.close(held.fd)
        except OSError:  # pragma: no cover
            pass
    _held.clear()


os.register_at_fork(after_in_child=_forget_after_fork)
