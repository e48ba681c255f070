"""Atomic file writes, shared by every part of gonio that saves something a user keeps, and
the one way to read a text file a user hands in (:func:`read_text`, bounded, regular files only).

A table, a plan, an export or a benchmark report is written to a temporary
file in the same folder, flushed to disk and renamed over the target in one
step, so a reader sees the old file or the new one, never half of one, and
a crash or Ctrl-C leaves the old file intact.
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
from pathlib import Path

#: The largest text file :func:`read_text` reads (a plan of every cell of the grid is ~150 MB).
MAX_TEXT_BYTES = 256 * 2 ** 20


def write_atomic(path, data) -> None:
    """Write ``data`` (str, bytes-like, or a callable taking a binary file) to ``path`` atomically.

    The temporary file is opened with mode 0o666, so the umask decides the
    permissions as for any ordinary file (``tempfile.mkstemp`` would leave
    it 0600).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder):
    """Make the rename durable where the platform allows it (best effort)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_path(path, error):
    """``path`` expanded (``~``) and checked to name an existing regular file; else ``error(message)``, raised.

    Nothing is opened: a FIFO, a device, a folder, a symlink loop or a
    ``~user`` that does not exist is refused from its ``stat`` alone, so a
    check never blocks and never has side effects.
    """
    text = os.fspath(path)
    try:
        expanded = os.path.expanduser(text)
    except (KeyError, RuntimeError, TypeError, ValueError):
        expanded = text
    if str(text).startswith("~") and expanded == text:  # ~nosuchuser: left as it is
        raise error("no such user's home folder (a path starting with ~NAME)")
    path = Path(expanded)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise error(_why(exc)) from None
    except ValueError:  # an embedded NUL byte
        raise error("is not a valid path") from None
    if stat.S_ISDIR(st.st_mode):
        raise error("is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise error("is not a regular file (a FIFO, a device or a socket); give a plain file")
    return path, st


def _why(exc):
    """What an OSError of a user's path means, in a few words."""
    if exc.errno == errno.ELOOP:
        return "is a symlink loop"
    if exc.errno in (errno.ENOENT, errno.ENOTDIR):
        return "cannot be read (no such file)"
    return f"cannot be read ({exc.strerror or exc})"


def read_text(path, error, max_bytes=MAX_TEXT_BYTES):
    """The UTF-8 text of a file a user gave; else ``error(message)``, raised, says why not.

    ``error`` builds the caller's own exception (a plan's, a rig's), so an
    unreadable file and one that is not text fail the same clear way
    wherever gonio reads one.  Only a regular file of at most ``max_bytes``
    is read (:func:`check_path`; it is opened non-blocking, so a file
    swapped for a FIFO after the check cannot hang the read either).  A
    leading UTF-8 byte-order mark is dropped.
    """
    path, st = check_path(path, error)
    if st.st_size > max_bytes:
        raise error(f"is too big ({st.st_size:,} bytes; at most {max_bytes:,})")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except OSError as exc:
        raise error(_why(exc)) from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise error("is not a regular file (a FIFO, a device or a socket); give a plain file")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise error(_why(exc)) from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise error(f"is too big (more than {max_bytes:,} bytes)")
    try:
        return data.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as exc:
        raise error(f"is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
