"""Atomic file writes, shared by every part of gonio that saves something a user keeps, and
the one way to read a text file a user hands in.

A table, a plan, an export or a benchmark report is written to a temporary
file in the same folder, flushed to disk and renamed over the target in one
step, so a reader sees the old file or the new one, never half of one, and
a crash or Ctrl-C leaves the old file intact.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path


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


def read_text(path, error):
    """The UTF-8 text of a file a user gave; else ``error(message)``, raised, says why not.

    ``error`` builds the caller's own exception (a plan's, a rig's), so an
    unreadable file and one that is not text fail the same clear way
    wherever gonio reads one.
    """
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"cannot be read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise error(f"is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
