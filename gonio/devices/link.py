"""``SerialLink``: one request, one reply, over a byte stream that may damage, lose or drop them.

The link is the connection half of the serial driver (as pymeasure's
adapters are to its instruments): it opens the port with
:func:`serial.serial_for_url`, frames requests with the codec of
:mod:`gonio.devices.protocol` and gets the matching reply back, whatever the
line does on the way.  It knows nothing of what the commands mean:
:class:`~gonio.devices.serial_rig.SerialRig` builds the commands on top of
:meth:`SerialLink.exchange`, and a test can give ``SerialRig`` any object
with the same few methods instead (see :class:`Link`).

Robustness, as the protocol prescribes (``docs/protocol.md`` section 1):

* every request carries an ID ``00``..``99`` (cycling, ``01`` first as in
  the protocol's worked exchange, then ``... 99, 00, 01``); the link reads
  lines until the reply with that ID arrives and discards replies with
  another ID (stale answers to requests it already gave up on);
* a damaged reply (bad checksum, malformed, longer than the protocol's
  :data:`~gonio.devices.protocol.MAX_LINE` bytes), no reply within
  ``reply_timeout`` or an ``RJ BADCK`` / ``RJ BADFRAME`` with our ID (our
  request was damaged on the way: this link never sends a malformed frame)
  makes it send the *same* request with the *same* ID again, at most
  ``retries`` more times; the rig answers a repeated identical request from
  its cache, so a retried ``MOVE`` or ``MEAS`` never moves or exposes twice;
* a line without a reply start character counts as a damaged reply too
  (the rig sends nothing unsolicited), except an empty line or one holding
  a request (``>``: our own echo on ``loop://``), which is ignored;
* a reply whose DATA the caller's ``parse`` refuses counts as damaged: the
  8-bit checksum lets about one multi-byte corruption in 256 through;
* while the line is damaging replies (``confirm="auto"``: for
  :data:`CONFIRM_WINDOW` requests after a damaged one) a reply is only
  taken once two copies of it agree byte for byte;
* when the port goes away (a USB adapter unplugged, the simulator closing
  the socket) it reopens the same URL, up to ``reconnect_attempts`` times
  per request with a doubling backoff, and sends the request again.

Reading is done in chunks, never byte by byte: on ports with a file
descriptor (serial ports, ptys, sockets) the port is non-blocking and the
link waits with ``select``; on other ports (``loop://``) it reads what is
waiting with a short timeout.  A line is never held beyond the protocol's
limit: the rest of an overlong line is skipped as it arrives.

Examples
--------
>>> from gonio.devices.link import SerialLink
>>> link = SerialLink("socket://127.0.0.1:7777", transcript="rig.log")  # doctest: +SKIP
>>> link.open()                                                          # doctest: +SKIP
>>> reply, _ = link.exchange("STATUS")                                   # doctest: +SKIP
>>> reply.busy, reply.flags, link.stats["retries"]                       # doctest: +SKIP
(False, <Flag.LAMP_OFF: 64>, 0)
"""

from __future__ import annotations

import collections
import os
import select
import time

import serial

from .base import DeviceConnectionError, DeviceTimeout
from .protocol import MAX_ID, MAX_LINE, REPLY_START, ProtocolError, Request, decode_reply
from .transcript import Transcript
from .urls import DeviceUrlError, check_device_url

BAUDRATE = 115200
#: Largest chunk read at once.
CHUNK = 4096
#: Blocking-read slice on ports without a file descriptor (``loop://``).
SLICE = 0.01
#: pyserial port classes whose file descriptor is read and written directly (their own read and write add a
#: ``select`` per call, each one more wait for the GIL under load); others (``spy://``, ``rfc2217://``) keep theirs.
_DIRECT_PORTS = ("serial.urlhandler.protocol_socket", "serial.serialposix")
#: Requests after a damaged reply during which ``confirm="auto"`` confirms every reply.
CONFIRM_WINDOW = 200
#: Reject reasons that mean our bytes were damaged on the way: the request is sent again.
DAMAGED = ("BADCK", "BADFRAME")
_START = REPLY_START.encode()
#: What :meth:`SerialLink._read_line` returns for a line longer than the protocol allows.
OVERLONG = object()


class _Drop(Exception):
    """The port went away (internal: triggers a reconnect)."""


class Link:
    """What :class:`~gonio.devices.serial_rig.SerialRig` needs of a link.

    :meth:`exchange` is the one request/reply call; the rest opens and
    closes, and keeps what errors report.  A link for tests subclasses this
    and overrides :meth:`exchange` (``tests/link_support.py`` answers a
    script); the defaults keep no transcript.
    """

    url = "link"

    def __init__(self):
        #: Counters of what the link went through (``retries``, ``damaged``, ``reconnects``, ...).
        self.stats = collections.Counter()
        self._open = False

    @property
    def is_open(self):
        return self._open

    def open(self):
        self._open = True

    def close(self):
        self._open = False

    def exchange(self, command, *args, wait=0.0, parse=None, describe=None):
        """Send ``command ARGS`` and return ``(reply, value)``: the rig's reply, ``OK`` or ``RJ``.

        ``wait`` seconds are added to the reply time-out (an exposure);
        ``parse(reply)`` turns an ``OK`` reply's DATA into ``value`` (a
        ValueError, IndexError or TypeError from it means the reply was
        damaged); ``describe`` is the request in words, for error messages.
        """
        raise NotImplementedError

    def note(self, text):
        """Add a remark (a decision taken) to the transcript."""

    def flush(self):
        """Write out the transcript (before an error is raised)."""

    def transcript_lines(self):
        """The last lines of the exchange, formatted (what errors carry)."""
        return []


class SerialLink(Link):
    """A protocol-v1 link on a serial port, a pty, a socket or ``loop://``.

    Parameters
    ----------
    url : str
        A rig's port as :func:`gonio.devices.urls.check_device_url` accepts it
        (test schemes allowed): ``/dev/ttyUSB0``, a pty path,
        ``socket://HOST:PORT``, ``rfc2217://HOST:PORT``, ``loop://``,
        ``spy://...``; anything else is a
        :class:`~gonio.devices.urls.DeviceUrlError`.  A path is checked to
        be a terminal device each time the port is opened.
    reply_timeout : float
        Seconds to wait for a reply before sending the request again
        (plus the ``wait`` of :meth:`exchange`).
    retries : int
        How many more times a request is sent after a lost or damaged reply.
    transcript : path or text file, optional
        Log of every line sent and received (see
        :class:`~gonio.devices.transcript.Transcript`).
    reconnect_attempts : int
        How many times, per request, the port is reopened after it went away.
    reconnect_backoff : float
        Seconds before the first reopening; doubled for each further one.
    confirm : {"auto", "always", "never"}
        Whether a reply is taken only once two copies agree (the rig repeats
        its cached reply to a repeated request): ``"auto"`` while the line
        has damaged a reply within the last :data:`CONFIRM_WINDOW` requests,
        always, or never.
    """

    def __init__(self, url, reply_timeout=0.5, retries=3, transcript=None, reconnect_attempts=3,
                 reconnect_backoff=0.05, confirm="auto"):
        if reply_timeout <= 0:
            raise ValueError(f"reply_timeout {reply_timeout!r} must be > 0 seconds")
        if retries < 0 or reconnect_attempts < 0:
            raise ValueError("retries and reconnect_attempts must be >= 0")
        confirm = {True: "always", False: "never"}.get(confirm, confirm)
        if confirm not in ("auto", "always", "never"):
            raise ValueError(f"confirm {confirm!r} must be 'auto', 'always' or 'never'")
        super().__init__()
        self.url = check_device_url(url, allow_test_schemes=True, check_path=False)
        self.reply_timeout = float(reply_timeout)
        self.retries = int(retries)
        self.reconnect_attempts = int(reconnect_attempts)
        self.reconnect_backoff = float(reconnect_backoff)
        self.confirm = confirm
        self._suspect_until = -1
        self.port = None
        self._fd = None
        self._direct = False
        self._buffer = bytearray()
        self._skipping = False  # inside an overlong line: drop bytes up to its LF
        self._next_id = 1  # 01 first, as in the protocol's worked exchange (section 7)
        self.transcript = Transcript(url, transcript)

    def __repr__(self):
        return f"SerialLink({self.url!r})"

    # ------------------------------------------------------------------ transcript

    def note(self, text):
        self.transcript.note(text)

    def flush(self):
        self.transcript.flush()

    def transcript_lines(self):
        return self.transcript.lines()

    # ------------------------------------------------------------------ port

    @property
    def is_open(self):
        return self.port is not None and self.port.is_open

    def open(self):
        """Open the port (DeviceConnectionError when it cannot be)."""
        if self.is_open:
            return
        self.transcript.reopen()
        try:
            self._open_port()
        except (serial.SerialException, OSError, ValueError) as error:
            self.port = None
            raise DeviceConnectionError(f"cannot open {self.url}: {error}", self.transcript_lines()) from error

    def close(self):
        """Close the port and the transcript file it opened (:meth:`open` opens both again)."""
        self._close_port()
        self.transcript.close()

    def _open_port(self):
        try:
            check_device_url(self.url, allow_test_schemes=True)  # a path: a terminal device, stat only
        except DeviceUrlError as error:
            raise serial.SerialException(error.problem) from None
        port = serial.serial_for_url(self.url, baudrate=BAUDRATE, timeout=SLICE, do_not_open=True)
        port.open()
        self.port = port
        self._buffer.clear()
        self._skipping = False
        try:
            self._fd = port.fileno()
        except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is both
            self._fd = None
        if self._fd is not None:
            port.timeout = 0  # non-blocking: we wait with select and read what has come
        self._direct = self._fd is not None and type(port).__module__ in _DIRECT_PORTS
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError):
            pass
        self.note(f"opened {self.url}")

    def _close_port(self):
        port, self.port, self._fd = self.port, None, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _reconnect(self, error, budget):
        """Reopen the port after it went away; ``budget[0]`` attempts are left for this request."""
        self.stats["disconnects"] += 1
        self.note(f"port went away ({error}); reconnecting")
        self._close_port()
        delay = self.reconnect_backoff
        last = error
        while budget[0] > 0:
            budget[0] -= 1
            time.sleep(delay)
            delay *= 2
            try:
                self._open_port()
            except (serial.SerialException, OSError, ValueError) as err:
                last = err
                self.note(f"reopening {self.url} failed: {err}")
                continue
            self.stats["reconnects"] += 1
            return
        self.flush()
        raise DeviceConnectionError(
            f"{self.url} went away ({error}) and did not come back after {self.reconnect_attempts} "
            f"reconnection attempt(s) (last: {last})", self.transcript_lines())

    def _write(self, frame):
        try:
            if self._direct:
                self._write_fd(frame)
            else:
                self.port.write(frame)
        except (serial.SerialException, OSError) as error:
            raise _Drop(error) from error
        self.stats["sent"] += 1
        self.transcript.log("TX", frame)

    def _write_fd(self, frame):
        """Write all of ``frame`` to the port's (non-blocking) descriptor, waiting only when its buffer is full."""
        view, deadline = memoryview(frame), time.monotonic() + self.reply_timeout
        while view:
            try:
                view = view[os.write(self._fd, view):]
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select((), (self._fd,), (), left)[1]:
                    raise serial.SerialTimeoutException(
                        f"the port took no bytes for {self.reply_timeout:g} s") from None

    def _read_line(self, deadline):
        """The next line (with its LF), :data:`OVERLONG`, or None when ``deadline`` passes first.

        A line longer than :data:`~gonio.devices.protocol.MAX_LINE` bytes
        (its LF, and a CR before it, aside) is reported as :data:`OVERLONG`
        as soon as it is seen; its remaining bytes are dropped as they
        arrive, so the buffer never holds more than a line and a chunk.
        """
        buf = self._buffer
        while True:
            at = buf.find(b"\n")
            if self._skipping:
                if at < 0:
                    buf.clear()
                else:
                    del buf[:at + 1]
                    self._skipping = False
                    continue
            elif at >= 0:
                line = bytes(buf[:at + 1])
                del buf[:at + 1]
                if len(line) - (2 if line.endswith(b"\r\n") else 1) > MAX_LINE:
                    return self._overlong(line)
                return line
            elif len(buf) > MAX_LINE + 1:  # (+1: a CR may end it)
                line = bytes(buf)
                buf.clear()
                self._skipping = True
                return self._overlong(line)
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                if self._fd is not None:
                    ready, _, _ = select.select((self._fd,), (), (), left)
                    if not ready:
                        return None
                    try:
                        chunk = os.read(self._fd, CHUNK) if self._direct else self.port.read(CHUNK)
                    except BlockingIOError:  # readable, then taken by nobody else: a spurious wake-up
                        continue
                    if not chunk:  # readable but nothing: the peer is gone
                        raise serial.SerialException("port readable but no data (peer closed?)")
                else:
                    chunk = self.port.read(min(CHUNK, max(1, self.port.in_waiting)))
            except (serial.SerialException, OSError, ValueError) as error:
                raise _Drop(error) from error
            buf += chunk

    def _overlong(self, line):
        self.transcript.log("RX", line[:64], f"damaged: a line longer than {MAX_LINE} bytes (first 64 shown)")
        return OVERLONG

    # ------------------------------------------------------------------ the exchange

    def _confirming(self):
        if self.confirm == "always":
            return True
        return self.confirm == "auto" and self.stats["requests"] <= self._suspect_until

    def _damaged(self, counter="damaged"):
        """The line damaged a reply: count it, and confirm replies for the next CONFIRM_WINDOW requests."""
        self.stats[counter] += 1
        self._suspect_until = self.stats["requests"] + CONFIRM_WINDOW

    def exchange(self, command, *args, wait=0.0, parse=None, describe=None):
        """Send one request and return ``(reply, value)``, handling retries and reconnections.

        The reply is the rig's ``OK`` or ``RJ`` reply to this request (an
        ``RJ`` other than ``BADCK``/``BADFRAME``: those mean the request was
        damaged, and it goes again).  ``wait`` is added to the reply
        time-out (the exposure of ``MEAS``/``REF``).  ``parse(reply)`` turns
        an ``OK`` reply's data into ``value``; a ValueError, IndexError or
        TypeError from it means the data were damaged on the way (in a way
        the 8-bit checksum missed): the request goes again.  While the line
        is damaging replies (or always, with ``confirm="always"``) a reply is
        only taken once two copies of it (the rig repeats its cached reply to
        the same request) agree byte for byte.  ``describe`` names the
        request in the DeviceTimeout raised when no valid reply came.
        """
        if not self.is_open:
            raise DeviceConnectionError(f"{self.url} is not open: call connect() first", self.transcript_lines())
        mid = self._next_id
        self._next_id = (mid + 1) % (MAX_ID + 1)
        frame = Request(mid, command, tuple(args)).encode()
        self.stats["requests"] += 1
        tries_left = self.retries
        budget = [self.reconnect_attempts]
        timeout = self.reply_timeout + wait
        copies = {}  # intact replies seen for this request: frame bytes -> count
        while True:
            try:
                self._write(frame)
                reply, key, why = self._await(mid, time.monotonic() + timeout)
            except _Drop as drop:
                self._reconnect(drop.args[0], budget)  # raises when it never comes back
                continue
            value = None
            if reply is not None and reply.ok and parse is not None:
                try:
                    value = parse(reply)
                except (ValueError, IndexError, TypeError) as error:
                    self._damaged()
                    self.note(f"reply data {reply.data!r} do not make sense ({error}): damaged on the way")
                    reply, why = None, f"damaged reply data ({error})"
            if reply is not None and self._confirming():
                seen = copies.get(key, 0)
                copies[key] = seen + 1
                if seen == 0:
                    if len(copies) == 1:  # the first copy: ask for the second one (not a failure)
                        self.stats["confirmations"] += 1
                        self.note(f"link damaging replies: asking for id {mid:02d} again to confirm")
                        continue
                    self.stats["damaged"] += 1
                    reply, why = None, "copies of the reply disagree"
            if reply is not None:
                return reply, value
            if tries_left <= 0:
                self.flush()
                what = describe or " ".join((command, *args))
                raise DeviceTimeout(
                    f"{self.url}: no valid reply to {what} (id {mid:02d}) after "
                    f"{self.retries + 1} attempt(s) of {timeout:g} s each; last: {why}",
                    self.transcript_lines())
            tries_left -= 1
            self.stats["retries"] += 1
            self.note(f"{why}: sending id {mid:02d} again")

    def _await(self, mid, deadline):
        """``(reply, frame, None)`` for the reply to ``mid``, or ``(None, None, why)`` when it must go again."""
        log = self.transcript.log
        while True:
            line = self._read_line(deadline)
            if line is None:
                self.stats["timeouts"] += 1
                self.note(f"no reply to id {mid:02d} in time")
                if self._skipping:
                    return None, None, f"no reply in time (still inside a line longer than {MAX_LINE} bytes)"
                return None, None, "no reply in time"
            if line is OVERLONG:
                self.stats["overlong"] += 1
                self._damaged()
                return None, None, f"damaged reply (a line longer than the protocol's limit of {MAX_LINE} bytes)"
            at = line.rfind(_START)
            if at < 0:
                if b">" in line or not line.strip():
                    # an empty line, or a request (our own echo on loop://, a second host on the line)
                    log("RX", line, "noise: no reply start character, ignored")
                    continue
                # the rig sends nothing unsolicited: most likely our reply with its start damaged
                self._damaged()
                log("RX", line, "damaged: no reply start character")
                return None, None, "damaged reply (no start character)"
            try:
                reply = decode_reply(line)
            except ProtocolError as error:
                self._damaged()
                log("RX", line, f"damaged ({error})")
                return None, None, f"damaged reply ({error.reason})"
            if reply.message_id is None:
                if not reply.ok and reply.reason in DAMAGED:
                    self._damaged("rejected_damaged")
                    log("RX", line, "our request arrived damaged (rig could not read the id)")
                    return None, None, f"request damaged on the way (RJ {reply.reason})"
                log("RX", line, "stale: reply without id, ignored")
                continue
            if reply.message_id != mid:
                self.stats["stale"] += 1
                log("RX", line, f"stale: awaiting id {mid:02d}, discarded")
                continue
            if not reply.ok and reply.reason in DAMAGED:
                self._damaged("rejected_damaged")
                log("RX", line, "our request arrived damaged")
                return None, None, f"request damaged on the way (RJ {reply.reason})"
            log("RX", line)
            return reply, line[at:].rstrip(b"\r\n"), None
