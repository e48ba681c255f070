"""The transcript of a link: every line sent and received, and every decision taken on it.

A :class:`Transcript` keeps the last :data:`TRANSCRIPT_LINES` entries in
memory (what a :class:`~gonio.devices.base.DeviceError` carries), writes
every entry to an optional transcript file, and sends it to the
``gonio.devices.link`` logger at DEBUG level, so an application can collect
the exchanges of all its links with the ordinary :mod:`logging` set-up::

    import logging

    logging.basicConfig(format="%(message)s")
    logging.getLogger("gonio.devices.link").setLevel(logging.DEBUG)

A file line is ``ISO-time DIR text``: ``DIR`` is ``TX`` (sent) or ``RX``
(received) followed by the ``repr`` of the bytes and, for a line that was
discarded, a note (``stale``, ``damaged``, ``noise``); ``--`` is a remark of
the link's (a timeout, a retry, a reconnection).  A logger record is the
same line with the link's URL after the time.
"""

from __future__ import annotations

import collections
import datetime
import logging
import time

#: How many lines of the exchange an error message carries.
TRANSCRIPT_LINES = 20

logger = logging.getLogger("gonio.devices.link")


def _stamp(t):
    return datetime.datetime.fromtimestamp(t).isoformat(timespec="microseconds")


def _text(direction, data, note):
    return note if direction == "--" else f"{data!r}{'  ' + note if note else ''}"


class Transcript:
    """What a link sent, received and decided, for ``url``.

    Parameters
    ----------
    url : str
        The link's address (named in the logger records).
    file : path or text file, optional
        Where every entry is written as well.  A path is opened for
        appending (again by :meth:`reopen` after :meth:`close`); a file
        object is written to and left open.
    """

    def __init__(self, url, file=None):
        self.url = url
        self._recent = collections.deque(maxlen=TRANSCRIPT_LINES)
        self._own = isinstance(file, (str, bytes)) or hasattr(file, "__fspath__")
        self._path = file if self._own else None
        self._file = open(file, "a", encoding="utf-8") if self._own else file

    def log(self, direction, data, note=""):
        """Record a line sent (``"TX"``) or received (``"RX"``), with an optional note."""
        t = time.time()
        data = bytes(data)
        self._recent.append((t, direction, data, note))
        if self._file is not None or logger.isEnabledFor(logging.DEBUG):
            stamp, text = _stamp(t), _text(direction, data, note)
            if self._file is not None:
                self._file.write(f"{stamp} {direction} {text}\n")
            logger.debug("%s %s %s %s", stamp, self.url, direction, text)

    def note(self, note):
        """Record a remark (a decision taken, not a line)."""
        self.log("--", b"", note)

    def lines(self):
        """The last entries, formatted with the time of day (what errors carry)."""
        return [f"{_stamp(t)[11:]} {direction} {_text(direction, data, note)}"
                for t, direction, data, note in self._recent]

    def flush(self):
        if self._file is not None:
            try:
                self._file.flush()
            except (OSError, ValueError):
                pass

    def close(self):
        """Flush the file, and close it if it was opened from a path."""
        self.flush()
        if self._own and self._file is not None:
            self._file.close()
            self._file = None

    def reopen(self):
        """Open the file from its path again after :meth:`close` (no-op otherwise)."""
        if self._own and self._file is None:
            self._file = open(self._path, "a", encoding="utf-8")
