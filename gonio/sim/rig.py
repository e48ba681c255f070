"""``SimulatedRig``: the rig side of protocol v1 (``docs/protocol.md``) as a pure state machine.

``SimulatedRig.handle(line)`` takes one request line (bytes, with or without
its ``\\n``) and returns the reply bytes, or ``None`` when there is nothing
to send (a line without a start character, or a reply dropped by fault
injection).  It does no I/O; :mod:`gonio.sim.server` carries the bytes over
a socket or a pty.  Time comes from an injectable ``clock`` (and ``sleep``
for the synchronous exposures), so tests can drive it with a fake clock.

The simulator's clock
    Everything (moves, homing, lamp drift) runs on the *rig clock*, in
    seconds of the simulated rig.  With ``speed`` S > 0 a rig second lasts
    S wall seconds (S = 1 real time, S = 0.1 ten times faster): the rig
    clock is ``(clock() - start) / S``.  With S = 0 (instant) the rig clock
    is virtual: it stands still between commands and jumps forward by each
    operation's nominal duration (a ``MOVE`` by its move time, ``HOME`` by
    the homing time, ``MEAS``/``REF`` by the exposure), so a move is over by
    the next command (the next ``STATUS`` is ``IDLE``) while lamp drift still
    sees the hours a real run would have taken.

Motion
    A ``MOVE`` answers ``OK BUSY`` at once.  Each axis follows the rig
    model's trapezoidal profile (its own speed and acceleration, all axes
    starting together); the rig is BUSY until ``rig.move_time`` (slowest
    axis plus settle) has passed, and ``POS`` gives the positions on those
    profiles.  ``HOME`` drives every axis to the home pose in
    ``home_time`` rig seconds (2 s; linear in time), then clears
    ``NOT_HOMED``, ``LIMIT`` and ``STALL``.  The rig boots parked at the home
    pose (its rig model's ``home_pose_deg``, a key of the rig file), not homed.  ``STOP`` and ``RESET`` freeze
    the axes where they are at once (no deceleration time); stopping a
    ``HOME`` leaves the rig ``NOT_HOMED``.

Order of the checks, when several reasons apply: the form of the request
first (``BADARG``: wrong count, not a finite number, not an accepted word),
then the rig's state, then the values.  ``MOVE``: ``BADARG``, ``BUSY``,
``FAULT`` (a fault flag latched), ``NOTHOMED``, ``RANGE``, ``BLOCKED`` (the
last two from ``rig.check_pose``; ``BLOCKED`` also sets the flag).
``MEAS``/``REF``: ``BADARG``, ``BUSY``, ``RANGE`` (exposure outside
``(0, 10000]`` ms).  ``HOME`` is refused only while BUSY (it is how a latched
``LIMIT``/``STALL`` is cleared).  ``SET GAIN`` with a number other than 1,
2, 4, 8 is ``RANGE``, with a non-number ``BADARG``.  ``RESET`` puts the
flags back to the power-up ``NOT_HOMED | LAMP_OFF`` (so it also clears
``SATURATED`` and ``BLOCKED``) and the gain to 1; the last-reply cache is
kept.

The last-reply cache: a request equal to the previous *readable* request
(same ID, command and arguments) is answered with the previous reply,
byte for byte, without executing it again.  Requests refused as ``BADCK``
or ``BADFRAME`` neither use nor replace the cache (the rig could not read
them), so a retry that arrives damaged does not break the retry after it.
The cache belongs to the rig, not to a connection: it survives a client
reconnecting (a host that reconnects and repeats its last request gets the
cached answer, which is what makes a retry across a reconnect safe).

Fault injection (all from the seed; the noise has its own stream, so
turning faults on does not change the readings):

``corrupt_rate`` P
    every byte of a sent reply except the final ``\\n`` is replaced, with
    probability P, by a different printable byte (0x20..0x7E).
``drop_rate`` P
    a reply is not sent at all with probability P; the request *was*
    executed and its reply cached (a retry gets it).
``stall_axis`` / ``stall_after`` N
    after N accepted moves, the next accepted move in which that axis
    travels stalls: when the axis is halfway (half its own profile time)
    the controller aborts the move, every axis stops where it is at that
    instant (the stalled one exactly at its midpoint), the rig goes IDLE
    and ``STALL`` latches (moves then ``RJ FAULT`` until ``RESET`` or
    ``HOME``).  It happens once (a move stopped or reset before the axis
    reached halfway does not use it up).

The counter :attr:`SimulatedRig.requests` (lines with a start character
handled) lets the server implement ``--disconnect-after``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .. import __version__
from ..devices.base import AXES, Pose
from ..devices.motion import trapezoid_travelled
from ..devices.protocol import (
    PROTOCOL_VERSION,
    REQUEST_START,
    Flag,
    ProtocolError,
    Reason,
    Reply,
    decode_request,
    format_number,
)
from ..reconstruction.sensor_noise import DEFAULT_DARK, DEFAULT_FULL_WELL, DEFAULT_LAMP, DEFAULT_READ_NOISE
from .optics import Optics

MODEL = "gonio-sim"
#: Rig seconds a HOME takes.
HOME_TIME = 2.0
MAX_EXPOSURE_MS = 10000.0
GAINS = (1, 2, 4, 8)
#: Wire symbols of the axes, in the order of ``gonio.devices.base.AXES``.
AXIS_SYMBOLS = ("LA", "LE", "SA", "SE")

_START = REQUEST_START.encode("ascii")
_BOOT_FLAGS = Flag.NOT_HOMED | Flag.LAMP_OFF
_FAULTS = Flag.faults()
_PRINTABLE = 0x7F - 0x20


def axis_index(name):
    """Index in ``AXES`` of an axis given by wire symbol (``LA``) or name (``light_azimuth``)."""
    text = str(name).strip()
    if text.upper() in AXIS_SYMBOLS:
        return AXIS_SYMBOLS.index(text.upper())
    if text.lower() in AXES:
        return AXES.index(text.lower())
    raise ValueError(f"no axis {name!r}; axes: {', '.join(AXIS_SYMBOLS)} ({', '.join(AXES)})")


class _Reject(Exception):
    def __init__(self, reason):
        self.reason = reason


class _Motion:
    """A move or a homing in progress, on the rig clock."""

    __slots__ = ("kind", "start", "target", "t0", "t_end", "durations", "stall_axis", "t_stall")

    def __init__(self, kind, start, target, t0, t_end, durations=None, stall_axis=None, t_stall=None):
        self.kind = kind              # "move" or "home"
        self.start = start            # tuple of 4 radians
        self.target = target
        self.t0 = t0
        self.t_end = t_end            # rig time when BUSY ends (settle included)
        self.durations = durations    # per-axis profile times (move), None (home: linear)
        self.stall_axis = stall_axis
        self.t_stall = t_stall

    def position(self, now, rig):
        """Axis positions at rig time ``now``."""
        t = now - self.t0
        if self.kind == "home":
            span = self.t_end - self.t0
            u = 1.0 if span <= 0 or t >= span else max(t, 0.0) / span
            return tuple(a + (b - a) * u for a, b in zip(self.start, self.target))
        out = []
        for i, (a, b) in enumerate(zip(self.start, self.target)):
            d = abs(b - a)
            if d == 0.0 or t >= self.durations[i]:
                out.append(b)
                continue
            axis = rig.axes[i]
            s = trapezoid_travelled(d, axis.speed, axis.accel, t)
            out.append(a + math.copysign(s, b - a))
        return tuple(out)


class SimulatedRig:
    """The rig side of protocol v1 for a reflectance ``table`` on a rig model.

    Parameters
    ----------
    table : ndarray ``(90, 90, 180, 3)``
        Reflectance (1/sr), negative = missing.
    rig : RigModel, optional
        Geometry and timing (default :meth:`RigModel.default`).
    speed : float
        Wall seconds per rig second (0 = instant, see the module notes).
    seed : int
        Seeds the noise and the fault injection; also the serial ``SIM-<seed>``.
    noise, read_noise, drift, lamp, dark, full_well
        The sensor (:mod:`gonio.sim.optics`).
    corrupt_rate, drop_rate, stall_axis, stall_after
        Fault injection (module notes).  ``stall_axis`` is an index into
        ``AXES``, a wire symbol or an axis name.
    clock, sleep
        Wall clock (seconds) and sleep function, for tests.
    """

    def __init__(self, table, rig=None, *, speed=0.0, seed=0, noise=True, read_noise=DEFAULT_READ_NOISE,
                 drift=0.0, lamp=DEFAULT_LAMP, dark=DEFAULT_DARK, full_well=DEFAULT_FULL_WELL,
                 corrupt_rate=0.0, drop_rate=0.0, stall_axis=None, stall_after=0, home_time=HOME_TIME,
                 clock=time.monotonic, sleep=time.sleep):
        from ..devices.rig_model import RigModel

        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed must be a number >= 0, got {speed!r}")
        for name, p in (("corrupt_rate", corrupt_rate), ("drop_rate", drop_rate)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        self.rig = RigModel.default() if rig is None else rig
        self.speed = float(speed)
        self.seed = int(seed)
        noise_seq, fault_seq = np.random.SeedSequence(self.seed).spawn(2)
        self.optics = Optics(table, self.rig, lamp=lamp, dark=dark, full_well=full_well, noise=noise,
                             read_noise=read_noise, drift=drift, rng=np.random.default_rng(noise_seq))
        self._faults_rng = np.random.default_rng(fault_seq)
        self.corrupt_rate = float(corrupt_rate)
        self.drop_rate = float(drop_rate)
        self.stall_axis = None if stall_axis is None else (
            stall_axis if isinstance(stall_axis, int) else axis_index(stall_axis))
        self.stall_after = int(stall_after)
        self.home_time = float(home_time)
        self._clock = clock
        self._sleep = sleep
        self._wall0 = clock()
        self._virtual = 0.0
        self.home_pose = self.rig.home_pose.as_tuple()
        self._id_data = (MODEL, str(PROTOCOL_VERSION), __version__, f"SIM-{self.seed:04d}")
        #: Requests handled (lines with a start character), for the server's disconnect-after.
        self.requests = 0
        self.accepted_moves = 0
        self._stalled_once = False
        self._last = None            # (Request, reply bytes)
        self._position = self.home_pose
        self._motion = None
        self.flags = _BOOT_FLAGS
        self.gain = 1
        self._handlers = {
            "ID": self._cmd_id, "HOME": self._cmd_home, "MOVE": self._cmd_move, "STATUS": self._cmd_status,
            "POS": self._cmd_pos, "MEAS": self._cmd_meas, "REF": self._cmd_ref, "SET": self._cmd_set,
            "GET": self._cmd_get, "STOP": self._cmd_stop, "RESET": self._cmd_reset,
        }

    # ------------------------------------------------------------------ clock and state

    def now(self):
        """The rig clock (seconds since the simulator started)."""
        if self.speed > 0:
            return (self._clock() - self._wall0) / self.speed
        return self._virtual

    def _spend(self, seconds):
        """Let ``seconds`` of rig time pass for a synchronous operation (an exposure)."""
        if self.speed > 0:
            self._sleep(seconds * self.speed)
        else:
            self._virtual += seconds

    def _update(self):
        """Finish a motion whose time is up; returns the rig time."""
        now = self.now()
        m = self._motion
        if m is not None:
            if m.t_stall is not None and now >= m.t_stall:
                position = list(m.position(m.t_stall, self.rig))
                i = m.stall_axis
                position[i] = 0.5 * (m.start[i] + m.target[i])
                self._position = tuple(position)
                self._motion = None
                self.flags |= Flag.STALL
                self._stalled_once = True
            elif now >= m.t_end:
                self._position = m.target
                self._motion = None
                if m.kind == "home":
                    self.flags &= ~(Flag.NOT_HOMED | Flag.LIMIT | Flag.STALL)
        return now

    @property
    def busy(self):
        self._update()
        return self._motion is not None

    def position(self):
        """Present axis positions (radians), interpolated while moving."""
        now = self._update()
        return self._position if self._motion is None else self._motion.position(now, self.rig)

    def _freeze(self):
        """Stop all axes where they are now."""
        now = self._update()
        m = self._motion
        if m is not None:
            self._position = m.position(now, self.rig)
            self._motion = None
            if m.kind == "home":
                self.flags |= Flag.NOT_HOMED

    # ------------------------------------------------------------------ lines

    def handle(self, line):
        """Reply bytes to one request line, or None (no start character, or reply dropped)."""
        if isinstance(line, str):
            line = line.encode("ascii", errors="replace")
        at = line.rfind(_START)
        if at < 0:
            return None
        self.requests += 1
        frame = line[at:]
        try:
            request = decode_request(frame)
        except ProtocolError as error:
            return self._transmit(self._reply(error.message_id, False, (error.reason,)))
        except UnicodeError:  # a non-ASCII byte in the frame: it cannot match its checksum
            head = frame[1:3]
            mid = int(head) if len(head) == 2 and head.isdigit() else None
            return self._transmit(self._reply(mid, False, (Reason.BADCK.value,)))
        last = self._last
        if last is not None and last[0] == request:
            return self._transmit(last[1])
        reply = self._execute(request)
        self._last = (request, reply)
        return self._transmit(reply)

    def _reply(self, mid, ok, data=(), busy=None):
        if busy is None:
            busy = self.busy
        return Reply(mid, ok, busy, self.flags, tuple(data)).encode()

    def _execute(self, request):
        self._update()
        handler = self._handlers.get(request.command)
        if handler is None:
            return self._reply(request.message_id, False, (Reason.UNKNOWN.value,))
        try:
            data, busy = handler(request.args)
        except _Reject as reject:
            return self._reply(request.message_id, False, (reject.reason.value,))
        return self._reply(request.message_id, True, data, busy)

    def _transmit(self, reply):
        """What goes on the wire for ``reply``: dropped (None) or corrupted, by the fault settings."""
        rng = self._faults_rng
        if self.drop_rate and rng.random() < self.drop_rate:
            return None
        if self.corrupt_rate:
            n = len(reply) - 1
            hit = np.flatnonzero(rng.random(n) < self.corrupt_rate)
            if hit.size:
                out = bytearray(reply)
                for i, r in zip(hit.tolist(), rng.integers(1, _PRINTABLE, hit.size).tolist()):
                    out[i] = 0x20 + ((out[i] - 0x20 + r) % _PRINTABLE if 0x20 <= out[i] < 0x7F else r)
                reply = bytes(out)
        return reply

    # ------------------------------------------------------------------ argument helpers

    @staticmethod
    def _no_args(args):
        if args:
            raise _Reject(Reason.BADARG)

    @staticmethod
    def _numbers(args, count):
        if len(args) != count:
            raise _Reject(Reason.BADARG)
        try:
            values = [float(a) for a in args]
        except ValueError:
            raise _Reject(Reason.BADARG) from None
        if not all(math.isfinite(v) for v in values):
            raise _Reject(Reason.BADARG)
        return values

    def _check_not_busy(self):
        if self._motion is not None:
            raise _Reject(Reason.BUSY)

    # ------------------------------------------------------------------ commands
    # Each returns (DATA words, busy or None = from the clock) or raises _Reject.

    def _cmd_id(self, args):
        self._no_args(args)
        return self._id_data, None

    def _cmd_status(self, args):
        self._no_args(args)
        return (), None

    def _cmd_pos(self, args):
        self._no_args(args)
        return tuple(format_number(math.degrees(a)) for a in self.position()), None

    def _cmd_home(self, args):
        self._no_args(args)
        self._check_not_busy()
        now = self.now()
        self._motion = _Motion("home", self._position, self.home_pose, now, now + self.home_time)
        if self.speed == 0:
            self._virtual += self.home_time
        return (), True

    def _cmd_move(self, args):
        degrees = self._numbers(args, 4)
        self._check_not_busy()
        if self.flags & _FAULTS:
            raise _Reject(Reason.FAULT)
        if self.flags & Flag.NOT_HOMED:
            raise _Reject(Reason.NOTHOMED)
        target = Pose.from_degrees(*degrees)
        verdict = self.rig.check_pose(target)
        if verdict == Reason.RANGE.value:
            raise _Reject(Reason.RANGE)
        if verdict == Reason.BLOCKED.value:
            self.flags |= Flag.BLOCKED
            raise _Reject(Reason.BLOCKED)
        self.flags &= ~Flag.BLOCKED
        start = self._position
        goal = target.as_tuple()
        duration = self.rig.move_time(Pose(*start), target)
        durations = [ax.travel_time(b - a) for a, b, ax in zip(start, goal, self.rig.axes)]
        now = self.now()
        self.accepted_moves += 1
        stall_axis = t_stall = None
        s = self.stall_axis
        if (s is not None and not self._stalled_once and self.accepted_moves > self.stall_after
                and goal[s] != start[s]):
            stall_axis, t_stall = s, now + 0.5 * durations[s]
        self._motion = _Motion("move", start, goal, now, now + duration, durations, stall_axis, t_stall)
        if self.speed == 0:
            self._virtual += duration
        return (), True

    def _exposure(self, args):
        (exposure,) = self._numbers(args, 1)
        self._check_not_busy()
        if not 0.0 < exposure <= MAX_EXPOSURE_MS:
            raise _Reject(Reason.RANGE)
        return exposure

    def _reading(self, args, reference):
        exposure = self._exposure(args)
        pose = Pose(*self._position)
        lamp_on = not (self.flags & Flag.LAMP_OFF)
        counts, saturated = self.optics.read(pose, exposure, self.gain, lamp_on, self.now() / 3600.0, reference)
        self._spend(exposure / 1000.0)
        if saturated:
            self.flags |= Flag.SATURATED
        else:
            self.flags &= ~Flag.SATURATED
        optics = self.optics
        return (*(format_number(c) for c in counts), format_number(optics.dark),
                format_number(optics.full_well)), None

    def _cmd_meas(self, args):
        return self._reading(args, reference=False)

    def _cmd_ref(self, args):
        return self._reading(args, reference=True)

    def _cmd_set(self, args):
        if len(args) != 2:
            raise _Reject(Reason.BADARG)
        key, value = args
        if key == "LAMP":
            if value == "ON":
                self.flags &= ~Flag.LAMP_OFF
            elif value == "OFF":
                self.flags |= Flag.LAMP_OFF
            else:
                raise _Reject(Reason.BADARG)
        elif key == "GAIN":
            (gain,) = self._numbers((value,), 1)
            if gain not in GAINS:
                raise _Reject(Reason.RANGE)
            self.gain = int(gain)
        else:
            raise _Reject(Reason.BADARG)
        return (), None

    def _cmd_get(self, args):
        if len(args) != 1:
            raise _Reject(Reason.BADARG)
        if args[0] == "LAMP":
            return ("OFF" if self.flags & Flag.LAMP_OFF else "ON",), None
        if args[0] == "GAIN":
            return (str(self.gain),), None
        raise _Reject(Reason.BADARG)

    def _cmd_stop(self, args):
        self._no_args(args)
        self._freeze()
        return (), None

    def _cmd_reset(self, args):
        self._no_args(args)
        self._freeze()
        self.flags = _BOOT_FLAGS
        self.gain = 1
        return (), None


__all__ = ["SimulatedRig", "HOME_TIME", "MODEL", "AXIS_SYMBOLS", "axis_index"]
