"""The store's way to SQLite: one connection per thread, and transactions on it.

Every connection is opened with ``journal_mode=WAL`` (readers, in this
process or read-only in others, never block the writer) and
``synchronous=FULL`` (a committed transaction is on disk when ``COMMIT``
returns), with foreign keys on, in autocommit mode, so that every
transaction is explicit::

    connections = Connections(path)
    with connections.write() as conn:       # BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error)
        conn.execute("INSERT ...")
    with connections.read() as conn:        # one consistent snapshot for several SELECTs
        ...
    connections.release()                   # this thread's connection (a thread about to end)
    connections.close()                     # no thread may use it any more

A thread gets its own connection on first use.  A thread that ends should
:meth:`~Connections.release` its connection; one it left open is closed
when another thread opens one.  Writers wait for each
other up to :data:`BUSY_TIMEOUT_S`.

``Connections(path, read_only=True)`` opens the file with SQLite's
``mode=ro`` (it must exist; the journal mode is left as the file has it):
it reads while a writer process writes, and SQLite itself refuses a write
on it.
"""

from __future__ import annotations

import sqlite3
import threading
import weakref
from pathlib import Path

from .errors import StoreError

__all__ = ["BUSY_TIMEOUT_S", "Connections"]

#: Seconds a writer waits for another writer (thread or process) before giving up.
BUSY_TIMEOUT_S = 30.0


class Connections:
    """The SQLite connections of every thread to the store file ``path``; :class:`StoreError` once closed."""

    def __init__(self, path, read_only=False):
        self.path = path
        self.read_only = read_only
        self._local = threading.local()
        self._lock = threading.Lock()
        self._connections = []  # (weakref to the thread, connection)
        self._closed = False

    def _connect(self):
        if self.read_only:  # SQLite's read-only open; the journal mode stays as the file has it
            target, uri, journal = f"{Path(self.path).resolve().as_uri()}?mode=ro", True, "PRAGMA journal_mode"
        else:
            target, uri, journal = self.path, False, "PRAGMA journal_mode = WAL"
        try:
            conn = sqlite3.connect(target, timeout=BUSY_TIMEOUT_S, isolation_level=None, uri=uri,
                                   check_same_thread=False)  # get() may close a dead thread's
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            mode = conn.execute(journal).fetchone()[0]  # reads the header: a file that is not SQLite fails here
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except sqlite3.DatabaseError as error:
            raise StoreError(f"store {self.path}: not a gonio store (SQLite: {error})") from None
        if not self.read_only and str(mode).lower() != "wal":
            conn.close()
            raise StoreError(f"store {self.path}: SQLite refused WAL mode (journal_mode {mode}); "
                             "is the file on a network share?")
        return conn

    def get(self) -> sqlite3.Connection:
        """This thread's connection (opened on first use)."""
        if self._closed:
            conn, self._local.conn = getattr(self._local, "conn", None), None
            if conn is not None:  # left open by close(): this thread may have been using it then
                conn.close()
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

    def release(self):
        """Close the calling thread's connection, if it has one (the next use opens a new one)."""
        conn = getattr(self._local, "conn", None)
        if conn is None:
            return
        self._local.conn = None
        with self._lock:
            self._connections = [(ref, other) for ref, other in self._connections if other is not conn]
        try:
            conn.close()
        except sqlite3.Error:  # pragma: no cover
            pass

    def write(self) -> Transaction:
        """A write transaction (``BEGIN IMMEDIATE``: takes the write lock at once, waiting up to the busy timeout)."""
        return Transaction(self.get(), "BEGIN IMMEDIATE")

    def read(self) -> Transaction:
        """A read transaction: one consistent snapshot for several SELECTs."""
        return Transaction(self.get(), "BEGIN")

    def close(self):
        """Close the store's connections; further use raises :class:`StoreError` in every thread.

        This thread's connection and those of threads that ended are closed
        at once.  A live thread's is closed by that thread, at its next use
        (which raises) or when it ends: it may be in the middle of a
        statement, and SQLite crashes on a connection closed under it.
        """
        with self._lock:
            self._closed = True
            connections, self._connections = self._connections, []
        me = threading.current_thread()
        for ref, conn in connections:
            thread = ref()
            if thread is None or thread is me or not thread.is_alive():
                try:
                    conn.close()
                except sqlite3.Error:  # pragma: no cover
                    pass
        self._local.conn = None


class Transaction:
    """``with`` block around one SQLite transaction on an autocommit connection: COMMIT, or ROLLBACK on error."""

    def __init__(self, conn, begin):
        self.conn = conn
        self.begin = begin

    def __enter__(self):
        self.conn.execute(self.begin)
        return TransactionConnection(self.conn)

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


class TransactionConnection:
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
