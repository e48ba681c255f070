"""Carry a :class:`~gonio.sim.rig.SimulatedRig`'s bytes over a TCP socket or a pty.

One client at a time, as on a serial port: the socket server accepts a
connection and serves it until the client closes it (or ``disconnect_after``
ends it), then accepts the next.  A client that connects while another is
served takes over (the older connection is closed): like a host re-opening
a serial port, the newest one holds the line, and a host that lost track of
a connection without closing it cannot lock the rig up.  The rig's state
(pose, flags, last-reply cache) lives across connections, as a real rig's
does when a host reopens its port.

Input is read in chunks and split on ``\\n``; the replies to the lines of
one chunk are sent together, in order.  A pending partial line longer than
:data:`MAX_PENDING` bytes (no ``\\n``: line noise) is cut to what follows its
last ``>``.  Sockets get ``TCP_NODELAY`` (one small reply per request must
not wait for Nagle's algorithm).

``disconnect_after`` N
    Socket: after the N-th request of a connection has been answered, the
    server closes that connection (the rest of the chunk is lost, as with a
    cable pulled) and accepts a new one; every connection gets N requests.
    Pty: a pty cannot be re-opened at the same path once its master is
    closed, so the pty instead goes deaf for :data:`PTY_OUTAGE` seconds
    (what a host sees when a USB adapter drops out and comes back): input
    arriving meanwhile is read and thrown away unanswered, then serving
    resumes, for another N requests.

The pty is put in raw mode (no echo, no CR/LF translation) and the
simulator keeps its own slave descriptor open, so a client can close and
re-open the path at will; a reply the client does not read while its input
queue is full is lost (a serial line has no flow control).

Stopping: the functions serve forever; the caller ends them with an
exception from a signal handler (:class:`Shutdown`), and the sockets and
descriptors are closed on the way out.  :func:`stop_at_end_of_stdin` turns
the end of standard input into such a signal, for a simulator that must
not outlive the process that launched it.
"""

from __future__ import annotations

import errno
import os
import select
import signal
import socket
import threading
import time
import tty
from urllib.parse import urlsplit

#: Bytes read at once.
CHUNK = 65536
#: Longest partial line kept while waiting for its ``\n``.
MAX_PENDING = 4096
#: Seconds a pty stays deaf for ``disconnect_after``.
PTY_OUTAGE = 0.5


class Shutdown(Exception):
    """Raised (by a signal handler) to stop serving."""


def stop_at_end_of_stdin():
    """SIGTERM this process once standard input ends, from a daemon thread.

    The pipe's far end closes when the process holding it exits for any
    reason, SIGKILL included, so a simulator started by a demo, a bench or
    the API service never outlives it.  The signal takes the same way out
    as ``kill``: the caller's handler raises :class:`Shutdown`.
    """
    def watch():
        try:
            while os.read(0, 4096):
                pass
        except OSError:
            pass
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="stdin-watch", daemon=True).start()


def parse_listen(url):
    """``(host, port)`` of ``socket://HOST:PORT`` (PORT 0: any free port); ValueError if malformed."""
    parts = urlsplit(str(url))
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "socket" or not parts.hostname or port is None or parts.path not in ("", "/"):
        raise ValueError(f"--listen {url!r} is not socket://HOST:PORT (e.g. socket://127.0.0.1:0 for any "
                         "free port)")
    return parts.hostname, port


class LineSplitter:
    """Split a byte stream into lines (without the ``\\n``), keeping the partial last line."""

    def __init__(self):
        self.pending = b""

    def feed(self, data):
        lines = (self.pending + data).split(b"\n")
        pending = lines.pop()
        if len(pending) > MAX_PENDING:
            at = pending.rfind(b">")
            pending = pending[at:] if 0 <= at and len(pending) - at <= MAX_PENDING else b""
        self.pending = pending
        return lines

    def clear(self):
        self.pending = b""


def _answer(rig, lines, budget):
    """Replies to ``lines`` and how many requests they were; stops after ``budget`` requests (None: all)."""
    out = []
    handled = 0
    for line in lines:
        before = rig.requests
        reply = rig.handle(line)
        if reply is not None:
            out.append(reply)
        if rig.requests != before:
            handled += 1
            if budget is not None and handled >= budget:
                break
    return b"".join(out), handled


# --------------------------------------------------------------------------- socket


def serve_connection(rig, conn, disconnect_after=None, server=None):
    """Serve one connected socket until the client closes it (or ``disconnect_after`` requests).

    With the listening ``server`` socket given, a new client connecting
    takes over: this connection is closed and the new one is returned (else
    None), so a host that lost track of its old connection is not locked out.
    """
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    splitter = LineSplitter()
    left = disconnect_after
    watch = [conn] if server is None else [conn, server]
    try:
        while True:
            ready, _, _ = select.select(watch, [], [])
            if server is not None and server in ready:
                newcomer, _ = server.accept()
                return newcomer
            data = conn.recv(CHUNK)
            if not data:
                return None
            out, handled = _answer(rig, splitter.feed(data), left)
            if out:
                conn.sendall(out)
            if left is not None:
                left -= handled
                if left <= 0:
                    try:
                        conn.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    return None
    except (ConnectionResetError, BrokenPipeError, TimeoutError):
        return None


def serve_socket(rig, host, port, announce=print, disconnect_after=None):
    """Listen on ``host:port`` and serve one client at a time, forever.

    ``announce(url)`` is called once the socket listens, with the real port
    (``socket://HOST:PORT``).
    """
    with socket.create_server((host, port), backlog=8) as server:
        announce(f"socket://{host}:{server.getsockname()[1]}")
        conn = None
        while True:
            if conn is None:
                conn, _ = server.accept()
            with conn:
                conn = serve_connection(rig, conn, disconnect_after, server)


# --------------------------------------------------------------------------- pty


def open_pty():
    """``(master_fd, slave_fd, slave_path)`` of a new pty in raw mode, master non-blocking."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def _write_dropping(fd, data):
    """Write what the pty takes; the rest is lost (no flow control on a serial line)."""
    while data:
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            return
        data = data[n:]


def _read_ready(fd, timeout=None):
    """Bytes available on ``fd`` (b"" if none arrived within ``timeout``)."""
    ready, _, _ = select.select([fd], [], [], timeout)
    if not ready:
        return b""
    try:
        return os.read(fd, CHUNK)
    except BlockingIOError:
        return b""
    except OSError as error:  # EIO: no slave open (cannot happen while we hold ours); wait a little
        if error.errno != errno.EIO:
            raise
        time.sleep(0.01)
        return b""


def serve_pty(rig, announce=print, disconnect_after=None, outage=PTY_OUTAGE):
    """Serve the rig on a new pty, forever; ``announce(path)`` gets the device path."""
    master, slave, path = open_pty()
    try:
        announce(path)
        splitter = LineSplitter()
        left = disconnect_after
        while True:
            data = _read_ready(master)
            if not data:
                continue
            out, handled = _answer(rig, splitter.feed(data), left)
            if out:
                _write_dropping(master, out)
            if left is not None:
                left -= handled
                if left <= 0:
                    deadline = time.monotonic() + outage
                    while (remaining := deadline - time.monotonic()) > 0:
                        _read_ready(master, remaining)
                    splitter.clear()
                    left = disconnect_after
    finally:
        os.close(master)
        os.close(slave)
