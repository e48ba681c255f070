"""Scripted counterparts for the rig tests, in the manner of PyMeasure's ``expected_protocol``.

* :class:`ScriptedPeer` is a rig behind a real TCP socket
  (``socket://127.0.0.1:PORT``) that follows a script of exact request bytes
  and the exact reply bytes it answers: the link's tests (``test_link.py``)
  and the byte-for-byte tests of ``SerialRig`` (``test_serial_rig_protocol.py``)
  talk to it through pyserial.
* :class:`ScriptedLink` is a link in memory that answers a script of
  request and reply words, so ``SerialRig``'s command layer is tested
  without any I/O (``test_serial_rig.py``); :func:`expected_protocol` gives a
  ``SerialRig`` over one and checks that the whole script was used.
"""

from __future__ import annotations

import socket
import threading
from contextlib import contextmanager

from gonio.devices.base import DeviceConnectionError, DeviceTimeout
from gonio.devices.link import Link
from gonio.devices.protocol import checksum, decode_reply
from gonio.devices.serial_rig import SerialRig


def req(body):
    """The exact request frame of ``body`` (e.g. ``"01 ID"``)."""
    return f">{body}*{checksum(body)}\n".encode()


def rep(body):
    """The exact reply frame of ``body`` (e.g. ``"01 OK IDLE 0041"``)."""
    return f"<{body}*{checksum(body)}\n".encode()


ID_OK = b"<01 OK IDLE 0041 gonio-sim 1 0.1.0 SIM-0001*BB\n"  # protocol.md section 7, verbatim
HELLO = (req("01 ID"), [ID_OK])
CLOSE = "close"      # script step: drop the connection and accept the next one
SILENT = []          # script step's replies: answer nothing
#: Reject reasons, and words the DeviceRejected of each must say.
REJECTS = [
    ("NOTHOMED", "call home() first"),
    ("RANGE", "outside its accepted range"),
    ("BLOCKED", "shadow the light"),
    ("BUSY", "still moving"),
    ("FAULT", "reset() and then home()"),
    ("BADARG", "did not accept the arguments"),
    ("UNKNOWN", "does not know this command"),
]


class ScriptedPeer:
    """A rig that follows a script: ``[(expected request bytes, [reply bytes, ...]) | CLOSE, ...]``."""

    def __init__(self, script):
        self.script = list(script)
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(5)
        self.url = f"socket://127.0.0.1:{self.server.getsockname()[1]}"
        self.received = []
        self.errors = []
        self.done = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _lines(self, conn):
        buf = b""
        while True:
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                yield line + b"\n"
            try:
                chunk = conn.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk

    def _run(self):
        try:
            conn, _ = self.server.accept()
            conn.settimeout(5)
            lines = self._lines(conn)
            for step in self.script:
                if step == CLOSE:
                    conn.close()
                    conn, _ = self.server.accept()
                    conn.settimeout(5)
                    lines = self._lines(conn)
                    continue
                expected, replies = step
                line = next(lines, None)
                self.received.append(line)
                if line != expected:
                    self.errors.append(f"expected {expected!r}, got {line!r}")
                    return
                for reply in replies:
                    conn.sendall(reply)
            self.done = True
            conn.settimeout(0.3)
            for line in lines:  # anything more is unexpected
                self.received.append(line)
                self.errors.append(f"unexpected request {line!r} after the script")
        except Exception as error:
            self.errors.append(f"peer failed: {error!r}")
        finally:
            self.server.close()

    def check(self, rig=None):
        if rig is not None:
            rig.close()
        self.thread.join(5)
        assert not self.errors, self.errors
        assert self.done, f"the script was not finished; received {self.received!r}"


def make(script, **options):
    """A :class:`ScriptedPeer` of ``script`` and a ``SerialRig`` on its URL (short time-outs)."""
    peer = ScriptedPeer(script)
    options.setdefault("reply_timeout", 0.2)
    options.setdefault("reconnect_backoff", 0.01)
    return peer, SerialRig(peer.url, **options)


class ScriptedLink(Link):
    """A link in memory answering ``[(request words, reply words), ...]`` in order.

    A request is the command and its arguments as ``SerialRig`` asks the
    link for them (``"MOVE 0 30 120 30"``); a reply is the reply's fields
    after the ID (``"OK BUSY 0000"``), framed and decoded with the codec so a
    malformed one fails as on the wire.  A request other than the next one
    of the script fails the test.  As :class:`~gonio.devices.link.SerialLink`
    does, a reply that ``parse`` refuses counts as damaged and the request
    goes again: the script's next pair must then be the same request, or the
    exchange ends in DeviceTimeout.
    """

    url = "scripted://"

    def __init__(self, script):
        super().__init__()
        self.script = list(script)
        #: ``(request words, wait)`` of every request taken from the script.
        self.sent = []

    def exchange(self, command, *args, wait=0.0, parse=None, describe=None):
        if not self.is_open:
            raise DeviceConnectionError(f"{self.url} is not open: call connect() first")
        self.stats["requests"] += 1
        request = " ".join((command, *args))
        while True:
            assert self.script, f"unexpected request {request!r}: the script has ended"
            expected, answer = self.script.pop(0)
            assert request == expected, f"expected request {expected!r}, got {request!r}"
            self.sent.append((request, wait))
            reply = decode_reply(rep(f"00 {answer}"))
            if not reply.ok or parse is None:
                return reply, None
            try:
                return reply, parse(reply)
            except (ValueError, IndexError, TypeError) as error:
                self.stats["damaged"] += 1
                if not (self.script and self.script[0][0] == request):
                    raise DeviceTimeout(f"{self.url}: no valid reply to {describe or request}; "
                                        f"last: damaged reply data ({error})") from error
                self.stats["retries"] += 1


@contextmanager
def expected_protocol(script, **options):
    """A ``SerialRig`` over an open :class:`ScriptedLink` of ``script``; on leaving, every pair must have been used."""
    link = ScriptedLink(script)
    link.open()
    yield SerialRig.over(link, **options)
    assert not link.script, f"requests the rig never sent: {link.script!r}"
