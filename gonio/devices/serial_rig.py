"""``SerialRig``: the :class:`~gonio.devices.base.Device` that speaks protocol v1 to a rig.

The same class drives a real rig on ``/dev/ttyUSB0``, the simulator over
``socket://127.0.0.1:7777`` or a pty path, and pyserial's ``loop://`` in
tests (``docs/protocol.md`` is the specification of the bytes).  It holds
the commands: what each one sends, how its reply is parsed and checked, and
what a reject or a fault flag means.  The connection (framing, message ids,
stale and damaged replies, retries, reconnections, the transcript) is a
:class:`~gonio.devices.link.SerialLink`, built from the URL, or any object
with the :class:`~gonio.devices.link.Link` interface::

    from gonio.devices.serial_rig import SerialRig

    with SerialRig("socket://127.0.0.1:7777", transcript="rig.log") as rig:
        rig.home()
        reading = rig.measure(10)

    rig = SerialRig.over(link)   # a link of one's own (a scripted one in tests)

The DATA of a reply must make sense (the right number of finite numbers,
counts within ``0..FULLWELL``, a gain of 1, 2, 4, 8...): the parse functions
here raise ValueError otherwise, and the link takes that for a reply
damaged on the way (the 8-bit checksum lets about one multi-byte corruption
in 256 through) and asks again.
"""

from __future__ import annotations

import math
import time

from .base import Device, DeviceError, DeviceFault, DeviceRejected, DeviceTimeout, Pose, Reading, Status
from .link import SerialLink
from .protocol import PROTOCOL_VERSION, Flag, format_number

#: The accepted gains (protocol section 4).
GAINS = (1, 2, 4, 8)
#: Seconds between two ``STATUS`` polls while the axes move: the protocol's shortest interval on hardware
#: (section 5).  The first poll follows the command at once, so a rig that is done by then (the simulator
#: at ``--speed 0``) is never waited for.
POLL_INTERVAL_S = 0.01
_FAULTS = Flag.faults()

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


def _numbers(reply, count):
    """The reply's DATA as ``count`` finite floats (ValueError naming the word otherwise: damaged data)."""
    if len(reply.data) != count:
        raise ValueError(f"{len(reply.data)} data words, expected {count}")
    values = []
    for i, word in enumerate(reply.data):
        try:
            value = float(word)
        except ValueError:
            raise ValueError(f"data word {i + 1} {word!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"data word {i + 1} {word!r} is not a finite number")
        values.append(value)
    return tuple(values)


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
    """``R G B DARK FULLWELL`` of a ``MEAS``/``REF`` reply; a ValueError naming the value that makes no sense.

    A NaN, infinite or negative count, a dark level or count above full well,
    or a full well <= 0 can only be damage on the line (or a faulty sensor):
    the link asks again, and names the value in the DeviceTimeout when it
    never comes right, so no such number is ever stored.
    """
    r, g, b, dark, full = _numbers(reply, 5)
    if not full > 0:
        raise ValueError(f"full well {full:g} is not > 0")
    for name, value in (("count R", r), ("count G", g), ("count B", b), ("dark level", dark)):
        if not 0 <= value <= full:
            raise ValueError(f"{name} {value:g} is outside 0..FULLWELL {full:g}")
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


class SerialRig(Device):
    """A protocol-v1 rig behind a link: a serial port, a pty, a socket, ``loop://``, or a link given.

    Parameters
    ----------
    url : str, optional
        A rig's port (:func:`gonio.devices.urls.check_device_url`, test
        schemes allowed): ``/dev/ttyUSB0``, a pty path, ``socket://HOST:PORT``,
        ``rfc2217://HOST:PORT``, ``loop://``, ``spy://...``; the rig
        talks over a :class:`~gonio.devices.link.SerialLink` built from it
        with the link options below.
    rig : RigModel, optional
        The rig's geometry, for move time-outs (default
        ``RigModel.default()``, loaded when first needed).
    reply_timeout, retries, transcript, reconnect_attempts, reconnect_backoff, confirm
        The link options: see :class:`~gonio.devices.link.SerialLink`
        (``transcript`` is a path or a text file that logs every line sent
        and received).
    poll_interval : float
        Seconds between two ``STATUS`` polls while the axes move (default
        :data:`POLL_INTERVAL_S`, the protocol's minimum on hardware; 0 polls
        as fast as the link answers).  The first poll after a ``MOVE`` or
        ``HOME`` goes out at once.
    link : Link, optional
        The link to talk over instead of one built from ``url`` (then
        ``url`` and the link options are not given); see :meth:`over`.
    """

    def __init__(self, url=None, rig=None, reply_timeout=0.5, retries=3, poll_interval=POLL_INTERVAL_S, transcript=None,
                 reconnect_attempts=3, reconnect_backoff=0.05, confirm="auto", *, link=None):
        if (url is None) == (link is None):
            raise TypeError("SerialRig needs a url or a link (one of them)")
        if link is None:
            link = SerialLink(url, reply_timeout=reply_timeout, retries=retries, transcript=transcript,
                              reconnect_attempts=reconnect_attempts, reconnect_backoff=reconnect_backoff,
                              confirm=confirm)
        #: The link the commands travel over.
        self.link = link
        self._rig = rig
        self.poll_interval = float(poll_interval)
        if not (math.isfinite(self.poll_interval) and self.poll_interval >= 0):
            raise ValueError(f"poll_interval {poll_interval!r} is not a number of seconds >= 0")
        self._position = None  # last known Pose (None: unknown, ask POS)
        self._gain = None      # last known gain (None: unknown, ask GET GAIN)
        self._info = None

    @classmethod
    def over(cls, link, rig=None, poll_interval=POLL_INTERVAL_S):
        """A SerialRig talking over ``link`` (any object with the :class:`~gonio.devices.link.Link` interface)."""
        return cls(rig=rig, poll_interval=poll_interval, link=link)

    # ------------------------------------------------------------------ properties

    @property
    def url(self):
        return self.link.url

    @property
    def stats(self):
        """The link's counters (``retries``, ``damaged``, ``reconnects``, ...)."""
        return self.link.stats

    @property
    def rig(self):
        """The rig's geometry (``RigModel.default()`` unless one was given)."""
        if self._rig is None:
            from .rig_model import RigModel

            self._rig = RigModel.default()
        return self._rig

    @property
    def is_open(self):
        return self.link.is_open

    def transcript_lines(self):
        """The last lines of the exchange, formatted (what errors carry)."""
        return self.link.transcript_lines()

    def open(self):
        """Open the link (without talking to the rig; :meth:`connect` does both)."""
        self.link.open()

    def _exchange(self, command, *args, wait=0.0, parse=None):
        """``(reply, value)`` of the link's exchange; an ``RJ`` reply raises DeviceRejected."""
        reply, value = self.link.exchange(command, *args, wait=wait, parse=parse, describe=_describe(command, args))
        if not reply.ok:
            self.link.flush()
            reason = reply.reason or "?"
            raise DeviceRejected(
                f"{self.url} refused {_describe(command, args)}: "
                f"{REASONS.get(reason, 'reason ' + reason)} (RJ {reason})",
                reason, self.transcript_lines())
        return reply, value

    # ------------------------------------------------------------------ Device

    def connect(self):
        """Open the port and check that the rig speaks protocol version 1."""
        self.open()
        try:
            info = self.identify()
        except DeviceError:
            self.link.close()
            raise
        if info["protocol"] != PROTOCOL_VERSION:
            self.link.close()
            raise ProtocolVersionError(
                f"{self.url}: the rig ({info['model']}, firmware {info['firmware']}) speaks protocol "
                f"version {info['protocol']}, this driver speaks version {PROTOCOL_VERSION} "
                "(docs/protocol.md); update gonio or the rig's firmware", self.transcript_lines())
        return self

    def identify(self) -> dict:
        """``{model, protocol, firmware, serial}`` from ``ID``."""
        _, self._info = self._exchange("ID", parse=_parse_id)
        return dict(self._info)

    def fault_error(self, flags, doing) -> DeviceFault:
        """The DeviceFault a latched fault in ``flags`` means while ``doing`` (for a host polling by itself)."""
        return self._fault(flags, doing)

    def _fault(self, flags, doing):
        faults = flags & Flag.faults()
        names = "|".join(Flag(faults).names())
        hint = {"STALL": "an axis stopped short of its target", "LIMIT": "an axis met a limit switch",
                "LAMP_FAULT": "the lamp failed or dropped out"}
        words = "; ".join(hint[n] for n in Flag(faults).names() if n in hint)
        self.link.flush()
        return DeviceFault(f"{self.url}: fault {names} while {doing} ({words}); call reset() and home()",
                           Flag(faults), self.transcript_lines())

    def _wait_idle(self, deadline, doing, first, faults=_FAULTS):
        """Poll ``STATUS`` until IDLE: at once after ``first`` (the command's reply), then every
        :attr:`poll_interval` seconds while the rig reports BUSY.

        DeviceFault on a flag of ``faults``; DeviceTimeout (after STOP) at ``deadline``.
        """
        reply = first
        while True:
            if reply.flags & faults:
                raise self._fault(reply.flags, doing)
            if reply is not first and not reply.busy:
                return reply
            if time.monotonic() > deadline:
                self.link.note(f"{doing} did not end in time: sending STOP")
                try:
                    self.stop()
                finally:
                    self._position = None
                self.link.flush()
                raise DeviceTimeout(f"{self.url}: {doing} did not end in time; the axes were stopped",
                                    self.transcript_lines())
            if reply is not first and self.poll_interval:
                time.sleep(self.poll_interval)
            reply, _ = self._exchange("STATUS")

    def home(self, timeout=60.0):
        """Home all axes; returns when IDLE and homed (DeviceFault, DeviceTimeout otherwise).

        A move still running (one a host that died mid-move left behind: the rig refuses HOME while BUSY)
        is waited for first, within the same ``timeout``.
        """
        timeout = 60.0 if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        self._position = None
        try:
            first, _ = self._exchange("HOME")
        except DeviceRejected as refused:
            if refused.reason != "BUSY":
                raise
            self.link.note("a move is still running: waiting for it to end before HOME")
            running, _ = self._exchange("STATUS")
            self._wait_idle(deadline, "the move running before homing", running, faults=Flag.NONE)
            first, _ = self._exchange("HOME")
        # a latched LIMIT or STALL is what HOME clears: judge the flags once homing has ended
        reply = self._wait_idle(deadline, "homing", first, faults=Flag.NONE)
        if reply.flags & (Flag.LIMIT | Flag.STALL):
            raise self._fault(reply.flags, "homing")
        if Flag.NOT_HOMED in reply.flags:
            raise DeviceFault(f"{self.url}: homing ended but the rig still reports NOT_HOMED",
                              reply.flags, self.transcript_lines())
        self.link.flush()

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
        self.link.flush()

    def start_move(self, pose: Pose) -> Status:
        """Send the ``MOVE`` to ``pose`` (radians) and return at once, the rig BUSY: the first half of :meth:`move_to`.

        For a host that waits elsewhere (an event loop polling :meth:`status`
        between other work, so that a ``STOP`` can go out mid-move): the move
        has settled at the first ``status()`` after this one that is not busy;
        a fault flag there is :meth:`fault_error`; the time-out to apply is the
        rig model's ``move_timeout``.  A refused move raises DeviceRejected and
        leaves the axes where they were.
        """
        if not isinstance(pose, Pose):
            raise TypeError(f"start_move needs a Pose, got {pose!r}")
        first, _ = self._exchange("MOVE", *(format_number(a) for a in pose.degrees()))
        self._position = None
        return Status(first.busy, first.flags)

    def settled(self, pose: Pose):
        """Note that a move started by :meth:`start_move` has settled at ``pose`` (what ``move_to`` remembers)."""
        self._position = pose
        self.link.flush()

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
        self.link.close()

    def __repr__(self):
        return f"SerialRig({self.url!r})"
