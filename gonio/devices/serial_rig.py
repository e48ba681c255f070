"""``SerialRig``: the :class:`~gonio.devices.base.Device` that speaks protocol v1 over a byte stream.

The same class drives a real rig on ``/dev/ttyUSB0``, the simulator over
``socket://127.0.0.1:7777`` or a pty path, and pyserial's ``loop://`` in
tests: the port is made by :func:`serial.serial_for_url` (``docs/protocol.md``
is the specification of the bytes).

Robustness, as the protocol prescribes (section 1):

* every request carries an ID ``00``..``99`` (cycling); the driver reads
  lines until the reply with that ID arrives and discards replies with
  another ID (stale answers to requests it already gave up on);
* a damaged reply (bad checksum, malformed), no reply within
  ``reply_timeout`` or an ``RJ BADCK`` (our request was damaged on the way)
  makes it send the *same* request with the *same* ID again, at most
  ``retries`` more times; the rig answers a repeated identical request from
  its cache, so a retried ``MOVE`` or ``MEAS`` never moves or exposes twice;
* a line without a reply start character counts as a damaged reply too
  (the rig sends nothing unsolicited), except an empty line or one holding
  a request (``>``: our own echo on ``loop://``), which is ignored;
* the DATA of a reply must make sense (the right number of finite numbers,
  counts within ``0..FULLWELL``, a gain of 1, 2, 4, 8...), otherwise the
  reply counts as damaged: the 8-bit checksum lets about one multi-byte
  corruption in 256 through;
* and while the link is damaging replies (``confirm="auto"``: for
  :data:`CONFIRM_WINDOW` requests after a damaged one) a reply is only
  taken once two copies of it agree byte for byte (the second is the rig's
  cached answer to the same request sent again), so a corrupted number
  whose checksum happens to match is never taken for a reading;
* when the port goes away (a USB adapter unplugged, the simulator closing
  the socket) it reopens the same URL, up to ``reconnect_attempts`` times
  with a short backoff, and sends the request again.

IDs start at ``01`` (as in the protocol's worked exchange) and go on
``... 99, 00, 01``.  ``RJ BADFRAME`` with our ID is treated like ``RJ
BADCK`` (this driver never sends a malformed frame: the line damaged it).

Every line sent and received, and every decision taken on it (stale,
damaged, timeout, reconnect), is kept in a short in-memory log that error
messages carry (``DeviceError.transcript``), and optionally written to a
transcript file.

Reading is done in chunks, never byte by byte: on ports with a file
descriptor (serial ports, ptys, sockets) the port is non-blocking and the
driver waits with ``select`` and reads whatever has arrived; on other ports
(``loop://``) it reads ``max(1, in_waiting)`` bytes with a short timeout.
The buffer is split on ``\\n``.
"""

from __future__ import annotations

import collections
import datetime
import math
import select
import time

import serial

from .base import (Device, DeviceConnectionError, DeviceError, DeviceFault, DeviceRejected, DeviceTimeout,
                   Pose, Reading, Status)
from .protocol import (MAX_ID, PROTOCOL_VERSION, REPLY_START, Flag, ProtocolError, Request, decode_reply,
                       format_number)

BAUDRATE = 115200
#: How many lines of the exchange an error message carries.
TRANSCRIPT_LINES = 20
#: Largest chunk read at once from a port with a file descriptor.
CHUNK = 4096
#: Blocking-read slice on ports without a file descriptor (``loop://``).
SLICE = 0.01
_START = REPLY_START.encode()
#: Requests after a damaged reply during which ``confirm="auto"`` confirms every reply.
CONFIRM_WINDOW = 200
#: The accepted gains (protocol section 4).
GAINS = (1, 2, 4, 8)

#: Reject reasons in words: what the rig refused and what to do about it.
REASONS = {
    "NOTHOMED": "the rig is not homed: call home() first",
    "RANGE": "a value is outside its accepted range (an axis limit of the rig's geometry, "
             "an exposure outside (0, 10000] ms, or a gain other than 1, 2, 4, 8)",
    "BLOCKED": "the pose is blocked: the arms would be closer than the rig's minimum angle between "
               "them (the sensor would shadow the light); choose another pose",
    "BUSY": "the axes are still moving: wait for the move to end, or stop() first",
    "FAULT": "a fault is latched (limit, stall or lamp): call reset() and then home() before moving",
    "BADARG": "the rig did not accept the arguments (wrong number, or not a number or accepted word)",
    "UNKNOWN": "the rig does not know this command (is it a protocol v1 rig?)",
    "BADCK": "the request kept arriving damaged (bad checksum): check the cable and the baud rate",
    "BADFRAME": "the request kept arriving malformed: check the cable and the baud rate",
}

#: Reject reasons that mean our bytes were damaged on the way: the request is sent again.
#: (This driver never sends a malformed frame, so BADFRAME with our ID is line damage too.)
DAMAGED = ("BADCK", "BADFRAME")


class ProtocolVersionError(DeviceError):
    """The device speaks another protocol version than this driver (1)."""


def _describe(command, args):
    """A request in words, for error messages."""
    if command == "MOVE" and len(args) == 4:
        la, le, sa, se = args
        return (f"MOVE to light azimuth {la}, elevation {le}, sensor azimuth {sa}, elevation {se} "
                "(degrees)")
    if command in ("MEAS", "REF") and args:
        return f"{command} (exposure {args[0]} ms)"
    return " ".join((command, *args))


def _stamp(t):
    return datetime.datetime.fromtimestamp(t).isoformat(timespec="microseconds")


def _numbers(reply, count):
    """The reply's DATA as ``count`` finite floats (ValueError otherwise: damaged data)."""
    if len(reply.data) != count:
        raise ValueError(f"{len(reply.data)} data words, expected {count}")
    values = tuple(float(x) for x in reply.data)
    if not all(math.isfinite(v) for v in values):
        raise ValueError("a number is not finite")
    return values


def _parse_id(reply):
    data = reply.data
    if len(data) >= 2 and data[1] != str(PROTOCOL_VERSION):
        # another protocol version may shape its ID reply otherwise: report it (connect() refuses it)
        words = (*data, "?", "?")
        return {"model": words[0], "protocol": int(words[1]) if words[1].isdigit() else words[1],
                "firmware": words[2], "serial": words[3]}
    if len(data) != 4:
        raise ValueError(f"{len(data)} data words, expected MODEL VERSION FIRMWARE SERIAL")
    model, _, firmware, serial_number = data
    return {"model": model, "protocol": PROTOCOL_VERSION, "firmware": firmware, "serial": serial_number}


def _parse_reading(reply):
    r, g, b, dark, full = _numbers(reply, 5)
    if not (full > 0 and 0 <= dark <= full and all(0 <= c <= full for c in (r, g, b))):
        raise ValueError("counts or dark level outside 0..FULLWELL")
    return r, g, b, dark, full


def _parse_pose(reply):
    return _numbers(reply, 4)


def _parse_gain(reply):
    (gain,) = _numbers(reply, 1)
    if gain not in GAINS:
        raise ValueError(f"gain {gain:g} is not one of {GAINS}")
    return int(gain)


def _parse_lamp(reply):
    if tuple(reply.data) not in (("ON",), ("OFF",)):
        raise ValueError("lamp state is neither ON nor OFF")
    return reply.data[0] == "ON"


class _Drop(Exception):
    """The port went away (internal: triggers a reconnect)."""


class SerialRig(Device):
    """A protocol-v1 rig on a serial port, a pty, a socket or ``loop://``.

    Parameters
    ----------
    url : str
        Anything :func:`serial.serial_for_url` opens: ``/dev/ttyUSB0``, a pty
        path, ``socket://HOST:PORT``, ``loop://``, ``spy://...``.
    rig : RigModel, optional
        The rig's geometry, for move time-outs (default
        ``RigModel.default()``, loaded when first needed).
    reply_timeout : float
        Seconds to wait for a reply before sending the request again
        (``MEAS``/``REF`` add their exposure).
    retries : int
        How many more times a request is sent after a lost or damaged reply.
    poll_interval : float
        Seconds between ``STATUS`` polls while the axes move: 0 for the
        simulator, 0.01 (the protocol's minimum) on hardware.
    transcript : path or text file, optional
        Log of every line sent and received: ``ISO-time DIR repr(bytes)``
        with ``DIR`` ``TX`` or ``RX`` and a note on lines that were
        discarded (``stale``, ``damaged``, ``noise``) and on timeouts and
        reconnections.  A path is opened for appending and closed by
        :meth:`close`; a file object is left open.
    reconnect_attempts : int
        How many times, per request, the port is reopened after it went away.
    reconnect_backoff : float
        Seconds before the first reopening; doubled for each further one.
    confirm : {"auto", "always", "never"}
        Whether a reply is taken only once two copies agree (the rig repeats
        its cached reply to a repeated request): ``"auto"`` while the link
        has damaged a reply within the last :data:`CONFIRM_WINDOW` requests
        (the 8-bit checksum misses about one multi-byte corruption in 256,
        so on a noisy line a damaged number could otherwise pass), always,
        or never.
    """

    def __init__(self, url, rig=None, reply_timeout=0.5, retries=3, poll_interval=0.0, transcript=None,
                 reconnect_attempts=3, reconnect_backoff=0.05, confirm="auto"):
        if reply_timeout <= 0:
            raise ValueError(f"reply_timeout {reply_timeout!r} must be > 0 seconds")
        if retries < 0 or reconnect_attempts < 0:
            raise ValueError("retries and reconnect_attempts must be >= 0")
        self.url = url
        self._rig = rig
        self.reply_timeout = float(reply_timeout)
        self.retries = int(retries)
        self.poll_interval = float(poll_interval)
        self.reconnect_attempts = int(reconnect_attempts)
        self.reconnect_backoff = float(reconnect_backoff)
        confirm = {True: "always", False: "never"}.get(confirm, confirm)
        if confirm not in ("auto", "always", "never"):
            raise ValueError(f"confirm {confirm!r} must be 'auto', 'always' or 'never'")
        self.confirm = confirm
        self._suspect_until = -1
        self.port = None
        self._fd = None
        self._buffer = bytearray()
        self._next_id = 1  # 01 first, as in the protocol's worked exchange (section 7)
        self._lines = collections.deque(maxlen=TRANSCRIPT_LINES)
        self._own_transcript = isinstance(transcript, (str, bytes)) or hasattr(transcript, "__fspath__")
        self._transcript = open(transcript, "a", encoding="utf-8") if self._own_transcript else transcript
        self._position = None  # last known Pose (None: unknown, ask POS)
        self._gain = None      # last known gain (None: unknown, ask GET GAIN)
        self._info = None
        #: Counters of what the link went through (for reports and tests).
        self.stats = collections.Counter()

    # ------------------------------------------------------------------ properties

    @property
    def rig(self):
        """The rig's geometry (``RigModel.default()`` unless one was given)."""
        if self._rig is None:
            from .rig_model import RigModel

            self._rig = RigModel.default()
        return self._rig

    @property
    def is_open(self):
        return self.port is not None and self.port.is_open

    # ------------------------------------------------------------------ transcript

    def _log(self, direction, data, note=""):
        t = time.time()
        self._lines.append((t, direction, bytes(data), note))
        if self._transcript is not None:
            text = note if direction == "--" else f"{bytes(data)!r}{'  ' + note if note else ''}"
            self._transcript.write(f"{_stamp(t)} {direction} {text}\n")

    def _note(self, note):
        self._log("--", b"", note)

    def transcript_lines(self):
        """The last lines of the exchange, formatted (what errors carry)."""
        out = []
        for t, direction, data, note in self._lines:
            stamp = _stamp(t)[11:]
            out.append(f"{stamp} {direction} {note}" if direction == "--"
                       else f"{stamp} {direction} {data!r}{'  ' + note if note else ''}")
        return out

    def _flush_transcript(self):
        if self._transcript is not None:
            try:
                self._transcript.flush()
            except (OSError, ValueError):
                pass

    # ------------------------------------------------------------------ port

    def open(self):
        """Open the port (without talking to the rig; :meth:`connect` does both)."""
        if self.is_open:
            return
        try:
            self._open_port()
        except (serial.SerialException, OSError, ValueError) as error:
            self.port = None
            raise DeviceConnectionError(f"cannot open {self.url}: {error}", self.transcript_lines()) from error

    def _open_port(self):
        port = serial.serial_for_url(self.url, baudrate=BAUDRATE, timeout=SLICE, do_not_open=True)
        port.open()
        self.port = port
        self._buffer.clear()
        try:
            self._fd = port.fileno()
        except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is both
            self._fd = None
        if self._fd is not None:
            port.timeout = 0  # non-blocking: we wait with select and read what has come
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError):
            pass
        self._note(f"opened {self.url}")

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
        self._note(f"port went away ({error}); reconnecting")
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
                self._note(f"reopening {self.url} failed: {err}")
                continue
            self.stats["reconnects"] += 1
            return
        self._flush_transcript()
        raise DeviceConnectionError(
            f"{self.url} went away ({error}) and did not come back after {self.reconnect_attempts} "
            f"reconnection attempt(s) (last: {last})", self.transcript_lines())

    def _write(self, frame):
        try:
            self.port.write(frame)
        except (serial.SerialException, OSError) as error:
            raise _Drop(error) from error
        self.stats["sent"] += 1
        self._log("TX", frame)

    def _read_line(self, deadline):
        """The next line (without LF), or None when ``deadline`` passes first."""
        buf = self._buffer
        while True:
            at = buf.find(b"\n")
            if at >= 0:
                line = bytes(buf[:at + 1])
                del buf[:at + 1]
                return line
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                if self._fd is not None:
                    ready, _, _ = select.select((self._fd,), (), (), left)
                    if not ready:
                        return None
                    chunk = self.port.read(CHUNK)
                    if not chunk:  # readable but nothing: the peer is gone
                        raise serial.SerialException("port readable but no data (peer closed?)")
                else:
                    chunk = self.port.read(max(1, self.port.in_waiting))
            except (serial.SerialException, OSError, ValueError) as error:
                raise _Drop(error) from error
            buf += chunk

    # ------------------------------------------------------------------ the exchange

    def _confirming(self):
        if self.confirm == "always":
            return True
        return self.confirm == "auto" and self.stats["requests"] <= self._suspect_until

    def _suspect(self):
        """The link damaged a reply: confirm replies for the next CONFIRM_WINDOW requests (``confirm="auto"``)."""
        self._suspect_until = self.stats["requests"] + CONFIRM_WINDOW

    def _exchange(self, command, *args, wait=0.0, parse=None):
        """Send one request and return ``(reply, value)``, handling retries and reconnections.

        ``wait`` is added to the reply time-out (the exposure of ``MEAS``/``REF``).
        ``parse(reply)`` turns an ``OK`` reply's data into ``value``; a
        ValueError, IndexError or TypeError from it means the data were
        damaged on the way (in a way the 8-bit checksum missed): the request
        goes again.  While the link is damaging replies (or always, with
        ``confirm="always"``) a reply is only taken once two copies of it
        (the rig repeats its cached reply to the same request) agree byte
        for byte.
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
                    self.stats["damaged"] += 1
                    self._suspect()
                    self._note(f"reply data {reply.data!r} do not make sense ({error}): damaged on the way")
                    reply, why = None, "damaged reply data"
            if reply is not None and self._confirming():
                seen = copies.get(key, 0)
                copies[key] = seen + 1
                if seen == 0:
                    if len(copies) == 1:  # the first copy: ask for the second one (not a failure)
                        self.stats["confirmations"] += 1
                        self._note(f"link damaging replies: asking for id {mid:02d} again to confirm")
                        continue
                    self.stats["damaged"] += 1
                    reply, why = None, "copies of the reply disagree"
            if reply is not None:
                if not reply.ok:
                    self._flush_transcript()
                    reason = reply.reason or "?"
                    raise DeviceRejected(
                        f"{self.url} refused {_describe(command, args)}: "
                        f"{REASONS.get(reason, 'reason ' + reason)} (RJ {reason})",
                        reason, self.transcript_lines())
                return reply, value
            if tries_left <= 0:
                self._flush_transcript()
                raise DeviceTimeout(
                    f"{self.url}: no valid reply to {_describe(command, args)} (id {mid:02d}) after "
                    f"{self.retries + 1} attempt(s) of {timeout:g} s each; last: {why}",
                    self.transcript_lines())
            tries_left -= 1
            self.stats["retries"] += 1
            self._note(f"{why}: sending id {mid:02d} again")

    def _await(self, mid, deadline):
        """``(reply, frame, None)`` for the reply to ``mid``, or ``(None, None, why)`` when it must go again."""
        while True:
            line = self._read_line(deadline)
            if line is None:
                self.stats["timeouts"] += 1
                self._note(f"no reply to id {mid:02d} in time")
                return None, None, "no reply in time"
            at = line.rfind(_START)
            if at < 0:
                if b">" in line or not line.strip():
                    # an empty line, or a request (our own echo on loop://, a second host on the line)
                    self._log("RX", line, "noise: no reply start character, ignored")
                    continue
                # the rig sends nothing unsolicited: most likely our reply with its start damaged
                self.stats["damaged"] += 1
                self._suspect()
                self._log("RX", line, "damaged: no reply start character")
                return None, None, "damaged reply (no start character)"
            try:
                reply = decode_reply(line)
            except ProtocolError as error:
                self.stats["damaged"] += 1
                self._suspect()
                self._log("RX", line, f"damaged ({error})")
                return None, None, f"damaged reply ({error.reason})"
            if reply.message_id is None:
                if not reply.ok and reply.reason in DAMAGED:
                    self.stats["rejected_damaged"] += 1
                    self._suspect()
                    self._log("RX", line, "our request arrived damaged (rig could not read the id)")
                    return None, None, f"request damaged on the way (RJ {reply.reason})"
                self._log("RX", line, "stale: reply without id, ignored")
                continue
            if reply.message_id != mid:
                self.stats["stale"] += 1
                self._log("RX", line, f"stale: awaiting id {mid:02d}, discarded")
                continue
            if not reply.ok and reply.reason in DAMAGED:
                self.stats["rejected_damaged"] += 1
                self._suspect()
                self._log("RX", line, "our request arrived damaged")
                return None, None, f"request damaged on the way (RJ {reply.reason})"
            self._log("RX", line)
            return reply, line[at:].rstrip(b"\r\n"), None

    # ------------------------------------------------------------------ Device

    def connect(self):
        """Open the port and check that the rig speaks protocol version 1."""
        self.open()
        try:
            info = self.identify()
        except DeviceError:
            self._close_port()
            raise
        if info["protocol"] != PROTOCOL_VERSION:
            self._close_port()
            self._flush_transcript()
            raise ProtocolVersionError(
                f"{self.url}: the rig ({info['model']}, firmware {info['firmware']}) speaks protocol "
                f"version {info['protocol']}, this driver speaks version {PROTOCOL_VERSION} "
                "(docs/protocol.md); update gonio or the rig's firmware", self.transcript_lines())
        return self

    def identify(self) -> dict:
        """``{model, protocol, firmware, serial}`` from ``ID``."""
        _, self._info = self._exchange("ID", parse=_parse_id)
        return dict(self._info)

    def _fault(self, flags, doing):
        faults = flags & Flag.faults()
        names = "|".join(Flag(faults).names())
        hint = {"STALL": "an axis stopped short of its target", "LIMIT": "an axis met a limit switch",
                "LAMP_FAULT": "the lamp failed or dropped out"}
        words = "; ".join(hint[n] for n in Flag(faults).names() if n in hint)
        self._flush_transcript()
        return DeviceFault(f"{self.url}: fault {names} while {doing} ({words}); call reset() and home()",
                           Flag(faults), self.transcript_lines())

    def _wait_idle(self, deadline, doing, first, faults=Flag.faults()):
        """Poll ``STATUS`` until IDLE; DeviceFault on a flag of ``faults``, DeviceTimeout (after STOP) at ``deadline``."""
        reply = first
        while True:
            if reply.flags & faults:
                raise self._fault(reply.flags, doing)
            if reply is not first and not reply.busy:
                return reply
            if time.monotonic() > deadline:
                self._note(f"{doing} did not end in time: sending STOP")
                try:
                    self.stop()
                finally:
                    self._position = None
                self._flush_transcript()
                raise DeviceTimeout(f"{self.url}: {doing} did not end in time; the axes were stopped",
                                    self.transcript_lines())
            if self.poll_interval:
                time.sleep(self.poll_interval)
            reply, _ = self._exchange("STATUS")

    def home(self, timeout=60.0):
        """Home all axes; returns when IDLE and homed (DeviceFault, DeviceTimeout otherwise)."""
        timeout = 60.0 if timeout is None else float(timeout)
        self._position = None
        first, _ = self._exchange("HOME")
        # a latched LIMIT or STALL is what HOME clears: judge the flags once homing has ended
        reply = self._wait_idle(time.monotonic() + timeout, "homing", first, faults=Flag.NONE)
        if reply.flags & (Flag.LIMIT | Flag.STALL):
            raise self._fault(reply.flags, "homing")
        if Flag.NOT_HOMED in reply.flags:
            raise DeviceFault(f"{self.url}: homing ended but the rig still reports NOT_HOMED",
                              reply.flags, self.transcript_lines())
        self._flush_transcript()

    def move_to(self, pose: Pose, timeout=None):
        """Move all four axes to ``pose`` (radians); returns once they have settled.

        ``timeout`` defaults to the rig model's ``move_timeout`` from the last
        known position (twice the predicted time plus one second).
        """
        if not isinstance(pose, Pose):
            raise TypeError(f"move_to needs a Pose, got {pose!r} (an unreachable cell has no pose)")
        if timeout is None:
            start = self._position if self._position is not None else self.position()
            timeout = self.rig.move_timeout(start, pose)
        args = [format_number(a) for a in pose.degrees()]
        t0 = time.monotonic()
        first, _ = self._exchange("MOVE", *args)  # a refused move leaves the axes (and _position) as they were
        self._position = None
        self._wait_idle(t0 + float(timeout), f"moving to {' '.join(args)} (degrees)", first)
        self._position = pose
        self._flush_transcript()

    def _reading(self, command, exposure_ms):
        exposure = float(exposure_ms)
        if not (math.isfinite(exposure) and exposure > 0):
            raise ValueError(f"exposure {exposure_ms!r} ms must be a positive number")
        gain = self.gain()
        reply, (r, g, b, dark, full) = self._exchange(command, format_number(exposure), wait=exposure / 1000.0,
                                                      parse=_parse_reading)
        return Reading((r, g, b), dark, full, exposure, gain, reply.flags, time.time())

    def measure(self, exposure_ms) -> Reading:
        """One exposure of the sensor (``MEAS``)."""
        return self._reading("MEAS", exposure_ms)

    def reference(self, exposure_ms) -> Reading:
        """One exposure of the lamp-monitor detector (``REF``)."""
        return self._reading("REF", exposure_ms)

    def set_lamp(self, on: bool):
        self._exchange("SET", "LAMP", "ON" if on else "OFF")

    def lamp(self) -> bool:
        return self._exchange("GET", "LAMP", parse=_parse_lamp)[1]

    def set_gain(self, gain: int):
        if gain not in GAINS:
            raise ValueError(f"gain {gain!r} is not one of {', '.join(map(str, GAINS))}")
        self._exchange("SET", "GAIN", str(int(gain)))
        self._gain = int(gain)

    def gain(self) -> int:
        """The sensor gain (asked once, then remembered)."""
        if self._gain is None:
            self._gain = self._exchange("GET", "GAIN", parse=_parse_gain)[1]
        return self._gain

    def status(self) -> Status:
        reply, _ = self._exchange("STATUS")
        return Status(reply.busy, reply.flags)

    def position(self) -> Pose:
        reply, degrees = self._exchange("POS", parse=_parse_pose)
        pose = Pose.from_degrees(*degrees)
        if not reply.busy:
            self._position = pose
        return pose

    def stop(self):
        self._exchange("STOP")
        self._position = None

    def reset(self):
        """Warm reboot: clears faults, stops motion; the rig is then NOT_HOMED, lamp off, gain 1."""
        self._exchange("RESET")
        self._position = None
        self._gain = 1

    def close(self):
        self._close_port()
        self._flush_transcript()
        if self._own_transcript and self._transcript is not None:
            self._transcript.close()
            self._transcript = None

    def __repr__(self):
        return f"SerialRig({self.url!r})"
