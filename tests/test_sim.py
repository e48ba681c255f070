"""``gonio sim``: the simulated rig, tested as a host sees it.

Most tests start the real simulator process (``python -m gonio sim``, via
:mod:`gonio.sim.launch`) and talk raw protocol lines built with the codec
over a TCP socket or the simulator's pty; nothing here uses the SerialRig
driver.  The timing of moves at speed > 0 (BUSY, interpolation, STOP) and
the reply faults are checked in-process on :class:`SimulatedRig` with a
fake clock, where they are deterministic and take no wall time.
"""

from __future__ import annotations

import itertools
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
import tty

import numpy as np
import pytest

from gonio.devices.base import Pose
from gonio.devices.kinematics import cos_theta_i
from gonio.devices.protocol import Flag, ProtocolError, Request, checksum, decode_reply
from gonio.devices.rig_model import RigModel
from gonio.reconstruction.grid import TABLE_SHAPE
from gonio.reconstruction.sensor_noise import DEFAULT_DARK, DEFAULT_FULL_WELL, DEFAULT_LAMP, DEFAULT_READ_NOISE
from gonio.sim.launch import simulator, start_simulator
from gonio.sim.optics import expected_sd
from gonio.sim.rig import HOME_TIME, SimulatedRig

MATERIAL = "glossy-plastic"
TIMEOUT = 5.0
_ids = itertools.count(1)
POSES = [(0, 30, 120, 30), (10, 40, 150, 20), (-45.5, 12.25, 134.5, 60), (90, 60, -90, 10), (0, 20, 180 - 35, 45)]


def frame(body):
    """A request frame of ``body`` with its correct checksum."""
    return f">{body}*{checksum(body)}\n".encode()


class Link:
    """A raw protocol connection: send request lines, read reply lines (socket or pty)."""

    def __init__(self, url):
        self.url = url
        self.buf = b""
        if url.startswith("socket://"):
            host, port = url[len("socket://"):].rsplit(":", 1)
            self.sock = socket.create_connection((host, int(port)), timeout=TIMEOUT)
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.fd = None
        else:
            self.sock = None
            self.fd = os.open(url, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(self.fd)

    def close(self):
        if self.sock is not None:
            self.sock.close()
        else:
            os.close(self.fd)

    def send(self, data):
        if self.sock is not None:
            self.sock.sendall(data)
        else:
            os.write(self.fd, data)

    def _recv(self, timeout):
        if self.sock is not None:
            self.sock.settimeout(timeout)
            try:
                return self.sock.recv(65536)
            except TimeoutError:
                return None
        ready, _, _ = select.select([self.fd], [], [], timeout)
        return os.read(self.fd, 65536) if ready else None

    def line(self, timeout=TIMEOUT):
        """The next reply line (bytes, with its ``\\n``); AssertionError on timeout or EOF."""
        deadline = time.monotonic() + timeout
        while b"\n" not in self.buf:
            data = self._recv(max(deadline - time.monotonic(), 0.001))
            assert data is not None, f"no reply within {timeout} s from {self.url} (have {self.buf!r})"
            assert data, f"{self.url} closed the connection"
            self.buf += data
        line, self.buf = self.buf.split(b"\n", 1)
        return line + b"\n"

    def raw(self, data):
        """Send raw bytes, return the decoded reply."""
        self.send(data)
        return decode_reply(self.line())

    def ask(self, command, *args, mid=None):
        """Send a fresh request (a new id unless given); the decoded reply, id checked."""
        mid = next(_ids) % 100 if mid is None else mid
        reply = self.raw(Request(mid, command, tuple(str(a) for a in args)).encode())
        assert reply.message_id == mid
        return reply

    def ok(self, command, *args):
        reply = self.ask(command, *args)
        assert reply.ok, f"{command} {args}: {reply}"
        return reply

    def home(self):
        """RESET, HOME, lamp on, gain 1: a known state (speed 0, so HOME is done at once)."""
        self.ok("RESET")
        self.ok("HOME")
        assert self.ok("STATUS").flags == Flag.LAMP_OFF
        self.ok("SET", "LAMP", "ON")

    def move(self, *degrees):
        assert self.ok("MOVE", *degrees).busy
        status = self.ok("STATUS")
        assert not status.busy
        return status


def reading(reply):
    """``(r, g, b, dark, full_well)`` of a MEAS/REF reply."""
    assert reply.ok and len(reply.data) == 5, reply
    return tuple(float(x) for x in reply.data)


@pytest.fixture(scope="module")
def noisy():
    """One simulator (speed 0, noise on, seed 7) shared by the tests; the boot replies are kept."""
    with simulator(MATERIAL, "--speed", 0, "--seed", 7) as (proc, url):
        link = Link(url)
        boot = (link.ask("ID"), link.ask("STATUS"), link.ask("POS"))
        link.close()
        yield proc, url, boot


@pytest.fixture
def link(noisy):
    connection = Link(noisy[1])
    yield connection
    connection.close()


@pytest.fixture(scope="module")
def table():
    from gonio.reconstruction.materials import builtin_table

    return builtin_table(MATERIAL).reshape(-1, 3)


@pytest.fixture(scope="module")
def rig():
    return RigModel.default()


# --------------------------------------------------------------------------- start and stop


def test_boot_state(noisy):
    proc, url, (ident, status, pos) = noisy
    assert url.startswith("socket://127.0.0.1:") and int(url.rsplit(":", 1)[1]) > 0
    assert ident.ok and ident.data == ("gonio-sim", "1", __import__("gonio").__version__, "SIM-0007")
    assert status.ok and not status.busy and status.flags == Flag.NOT_HOMED | Flag.LAMP_OFF
    assert tuple(float(x) for x in pos.data) == RigModel.default().home_pose_deg


def test_launcher_reports_a_failed_start():
    from gonio.sim.launch import SimulatorStartError

    with pytest.raises(SimulatorStartError, match="no-such-material"):
        start_simulator("no-such-material")


def _gone(pid, timeout=10.0):
    """True once ``pid`` has exited (a zombie waiting for its reaper counts as exited)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except OSError:
            return True
        time.sleep(0.05)
    return False


def test_a_simulator_ends_with_the_process_that_started_it_even_on_sigkill():
    """A demo or a service killed with kill -9 must not leave its simulator serving (an orphan)."""
    parent = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\n"
         "from gonio.sim.launch import start_simulator\n"
         f"proc, url = start_simulator({MATERIAL!r}, '--speed', '0')\n"
         "print(proc.pid, flush=True)\n"
         "time.sleep(600)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert not _gone(child, timeout=0.5), "the simulator should be serving while its parent lives"
        parent.kill()
        parent.wait()
        assert _gone(child), "the simulator outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.stdout.close()


def test_a_simulator_run_by_hand_keeps_serving_with_stdin_at_its_end():
    """Without --until-stdin-closes (a person's `gonio sim ... < /dev/null &`), the end of stdin is no signal."""
    proc = subprocess.Popen([sys.executable, "-m", "gonio", "sim", "--material", MATERIAL, "--speed", "0",
                             "--listen", "socket://127.0.0.1:0"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("listening on ")
        assert not _gone(proc.pid, timeout=1.0)
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()


@pytest.mark.parametrize("material", ["no-such-material", "/nonexistent/table.binary"])
def test_bad_material_is_a_one_line_error(material):
    result = subprocess.run([sys.executable, "-m", "gonio", "sim", "--material", material, "--listen",
                             "socket://127.0.0.1:0"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gonio: error: "), result.stderr


# --------------------------------------------------------------------------- commands and rejects


def test_nothomed_then_home_move_idle(link):
    link.ok("RESET")
    reply = link.ask("MOVE", 0, 30, 120, 30)
    assert not reply.ok and reply.reason == "NOTHOMED" and reply.flags & Flag.NOT_HOMED
    home = link.ok("HOME")
    assert home.busy
    assert link.ok("STATUS").flags == Flag.LAMP_OFF  # speed 0: homing is over at the next request
    move = link.ok("MOVE", 0, 30, 120, 30)
    assert move.busy
    status = link.ok("STATUS")
    assert not status.busy and status.flags == Flag.LAMP_OFF
    assert tuple(float(x) for x in link.ok("POS").data) == (0, 30, 120, 30)


def test_rejects(link):
    link.home()
    for args in [(0, 90, 120, 30), (0, 30, 170, 30), (200, 30, 0, 30), (0, -1, 120, 30)]:
        assert link.ask("MOVE", *args).reason == "RANGE", args
    blocked = link.ask("MOVE", 0, 30, 0, 30)  # the arms coincide
    assert blocked.reason == "BLOCKED" and blocked.flags & Flag.BLOCKED
    assert link.ask("STATUS").flags & Flag.BLOCKED
    assert not link.ok("MOVE", 0, 30, 120, 30).flags & Flag.BLOCKED  # cleared by the next accepted move
    assert link.ask("FOO").reason == "UNKNOWN"
    assert link.ask("status").reason == "UNKNOWN"
    for command, *args in [("MOVE", 1, 2, 3), ("MOVE", 1, 2, 3, "x"), ("MOVE", 0, "nan", 120, 30),
                           ("MEAS",), ("MEAS", "abc"), ("REF", 1, 2), ("SET", "GAIN", "x"), ("SET", "LAMP", "DIM"),
                           ("SET", "FOO", 1), ("GET",), ("GET", "FOO"), ("STATUS", 1), ("HOME", 1)]:
        assert link.ask(command, *args).reason == "BADARG", (command, args)
    for command, *args in [("MEAS", 0), ("MEAS", -1), ("REF", 10001), ("SET", "GAIN", 3)]:
        assert link.ask(command, *args).reason == "RANGE", (command, args)
    link.ok("SET", "GAIN", 4)
    assert link.ok("GET", "GAIN").data == ("4",)
    assert link.ok("GET", "LAMP").data == ("ON",)
    link.ok("RESET")
    assert link.ok("GET", "GAIN").data == ("1",) and link.ok("GET", "LAMP").data == ("OFF",)


def test_badck_with_and_without_readable_id(link):
    reply = link.raw(b">42 STATUS*00\n")
    assert reply.message_id == 42 and not reply.ok and reply.reason == "BADCK"
    reply = link.raw(b">4x STATUS*00\n")
    assert reply.message_id is None and reply.reason == "BADCK"
    assert link.raw(b">4x STATUS*" + checksum("4x STATUS").encode() + b"\n").reason == "BADFRAME"
    reply = link.raw(b">43 STAT\xffUS*00\n")  # a non-ASCII byte in the frame
    assert reply.message_id == 43 and reply.reason == "BADCK"
    assert link.raw(b">44 STATUS\n").reason == "BADFRAME"  # no checksum field


def test_garbage_is_discarded(link):
    link.send(b"line noise without a start character\n\r\n\n")
    reply = link.raw(b"\x00\x7fjunk>12 half-sent>>" + frame("45 STATUS"))
    assert reply.ok and reply.message_id == 45
    assert link.raw(b"zz" + frame("46 GET GAIN")[:-1] + b"\r\n").message_id == 46  # CR tolerated
    assert link.buf == b""


def test_identical_retry_is_answered_from_the_cache(link):
    link.home()
    link.move(0, 30, 120, 30)
    meas = frame("50 MEAS 10")
    first = (link.send(meas), link.line())[1]
    assert link.raw(meas) == decode_reply(first)
    link.send(meas)
    assert link.line() == first  # byte for byte: not exposed again, same noise
    assert link.raw(b">50 MEAS 10*00\n").reason == "BADCK"  # a damaged retry ...
    link.send(meas)
    assert link.line() == first  # ... does not replace the cache
    again = reading(link.ask("MEAS", 10, mid=51))
    assert again[:3] != reading(decode_reply(first))[:3]  # a new id: a new exposure, new noise
    # A rejected request is cached too, and a different request in between ends the cache.
    assert link.raw(frame("52 FOO")).reason == "UNKNOWN"
    assert link.raw(frame("52 FOO")).reason == "UNKNOWN"
    link.ok("STATUS")
    fresh = reading(link.raw(frame("50 MEAS 10")))
    assert fresh[:3] != reading(decode_reply(first))[:3]


# --------------------------------------------------------------------------- readings


def test_noise_statistics(link, rig, table):
    pose = (10, 40, 150, 20)
    link.home()
    link.move(*pose)
    gain, exposure = 2, 10.0
    link.ok("SET", "GAIN", gain)
    readings = np.array([reading(link.ask("MEAS", exposure)) for _ in range(200)])
    p = Pose.from_degrees(*pose)
    signal = gain * exposure * DEFAULT_LAMP * table[rig.cell_of_pose(p)] * cos_theta_i(p)
    assert np.all(signal > 1000)
    sd = np.array([expected_sd(s, gain, DEFAULT_READ_NOISE) for s in signal])
    mean = readings[:, :3].mean(axis=0)
    np.testing.assert_array_less(np.abs(mean - (DEFAULT_DARK + signal)), 4.5 * sd / math.sqrt(200))
    ratio = readings[:, :3].std(axis=0, ddof=1) / sd
    assert np.all(np.abs(ratio - 1) < 0.2), ratio
    assert np.all(readings[:, 3] == DEFAULT_DARK) and np.all(readings[:, 4] == DEFAULT_FULL_WELL)


def test_saturation_flag(link):
    link.home()
    link.move(0, 30, 120, 30)
    link.ok("SET", "GAIN", 8)
    ref = link.ok("REF", 10000)
    assert ref.flags & Flag.SATURATED and reading(ref)[:3] == (DEFAULT_FULL_WELL,) * 3
    assert link.ok("STATUS").flags & Flag.SATURATED
    meas = link.ok("MEAS", 1)
    assert not meas.flags & Flag.SATURATED and max(reading(meas)[:3]) < DEFAULT_FULL_WELL


def test_lamp_off_reads_dark(link):
    link.home()
    link.move(0, 30, 120, 30)
    link.ok("SET", "LAMP", "OFF")
    r, g, b, dark, _ = reading(link.ok("MEAS", 100))
    assert all(abs(c - dark) < 6 * DEFAULT_READ_NOISE for c in (r, g, b))


def test_noise_free_round_trip_over_the_pty(rig, table):
    """Over the pty, --no-noise: readings give back the table to 1e-9 through the host's formula."""
    with simulator(MATERIAL, "--speed", 0, "--no-noise", pty=True) as (proc, path):
        assert path.startswith("/dev/")
        link = Link(path)
        try:
            link.home()
            for gain in (1, 4):
                link.ok("SET", "GAIN", gain)
                for pose in POSES:
                    p = Pose.from_degrees(*pose)
                    assert rig.check_pose(p) is None
                    link.move(*pose)
                    m = reading(link.ok("MEAS", 10))
                    r = reading(link.ok("REF", 10))
                    expected = table[rig.cell_of_pose(p)]
                    assert np.all(expected > 1e-3)
                    rho = (np.array(m[:3]) - m[3]) / ((np.array(r[:3]) - r[3]) * cos_theta_i(p))
                    np.testing.assert_allclose(rho, expected, rtol=1e-9, atol=0)
            assert reading(link.ok("REF", 10))[:3] == (gain * 10 * DEFAULT_LAMP + DEFAULT_DARK,) * 3
        finally:
            link.close()


# --------------------------------------------------------------------------- faults and connections


def test_stall_latches_until_reset_then_sigterm():
    with simulator(MATERIAL, "--speed", 0, "--stall-axis", "SA", "--stall-after", 1) as (proc, url):
        link = Link(url)
        link.home()
        assert link.move(0, 30, 120, 30).flags == Flag.NONE  # move 1: fine
        link.ok("MOVE", 0, 30, 140, 40)                       # move 2: the sensor azimuth stalls halfway
        status = link.ok("STATUS")
        assert not status.busy and status.flags & Flag.STALL
        pos = [float(x) for x in link.ok("POS").data]
        assert pos[2] == pytest.approx(130) and 30 < pos[3] < 40  # the others stopped with it
        assert link.ask("MOVE", 0, 30, 120, 30).reason == "FAULT"
        assert link.ask("MOVE", 0, 30, 120, 30).reason == "FAULT"  # (the cached reply)
        assert reading(link.ok("MEAS", 10))  # readings are still allowed
        link.ok("RESET")
        status = link.ok("STATUS")
        assert status.flags == Flag.NOT_HOMED | Flag.LAMP_OFF
        assert link.ask("MOVE", 0, 30, 120, 30).reason == "NOTHOMED"
        link.home()
        assert link.move(0, 30, 120, 30).flags == Flag.NONE  # the stall happened once
        link.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(TIMEOUT) == 0


def test_home_clears_a_stall():
    with simulator(MATERIAL, "--speed", 0, "--stall-axis", "la") as (proc, url):
        link = Link(url)
        link.home()
        link.ok("MOVE", 20, 30, 120, 30)
        assert link.ok("STATUS").flags & Flag.STALL
        assert float(link.ok("POS").data[0]) == pytest.approx(10)
        assert link.ask("MOVE", 0, 30, 120, 30).reason == "FAULT"
        link.ok("HOME")
        assert link.ok("STATUS").flags == Flag.NONE
        link.move(0, 30, 120, 30)
        link.close()


def test_disconnect_after_reconnect_takeover_then_sigint():
    with simulator(MATERIAL, "--speed", 0, "--disconnect-after", 3) as (proc, url):
        for _ in range(2):
            link = Link(url)
            for _ in range(3):
                link.ok("STATUS")
            link.send(frame("77 STATUS"))
            with pytest.raises(AssertionError, match="closed the connection"):
                link.line()
            link.close()
        link = Link(url)  # the state survived the reconnects
        assert link.ok("GET", "GAIN").data == ("1",)
        newer = Link(url)  # a new client takes the line over: the older connection is closed
        assert newer.ok("GET", "GAIN").data == ("1",)
        with pytest.raises(AssertionError, match="closed the connection"):
            link.line(timeout=2)
        link.close()
        newer.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(TIMEOUT) == 0


# --------------------------------------------------------------------------- in-process, fake clock


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, seconds):
        self.t += seconds


@pytest.fixture(scope="module")
def flat_table():
    return np.full(TABLE_SHAPE, 0.1)


def _rig(flat_table, **options):
    clock = FakeClock()
    sim = SimulatedRig(flat_table, speed=options.pop("speed", 1.0), clock=clock, sleep=clock.sleep, **options)
    counter = itertools.count(1)

    def ask(command, *args):
        mid = next(counter) % 100
        line = sim.handle(Request(mid, command, tuple(str(a) for a in args)).encode())
        return None if line is None else decode_reply(line)

    return sim, clock, ask


def test_timing_busy_interpolation_and_stop(flat_table, rig):
    sim, clock, ask = _rig(flat_table, speed=0.5, noise=False)
    assert ask("HOME").busy
    clock.t += HOME_TIME * 0.5 * 0.5
    assert ask("STATUS").busy and ask("MOVE", 0, 30, 120, 30).reason == "BUSY"
    clock.t += HOME_TIME * 0.5 * 0.5 + 1e-6
    assert not ask("STATUS").busy and not ask("STATUS").flags & Flag.NOT_HOMED
    a, b = rig.home_pose, Pose.from_degrees(0, 30, 120, 30)
    duration = rig.move_time(a, b)  # rig seconds; 0.5 wall seconds each
    assert ask("MOVE", 0, 30, 120, 30).busy
    for command, args in [("MOVE", (0, 30, 120, 30)), ("MOVE", (0, 90, 120, 30)), ("HOME", ()), ("MEAS", (10,)),
                          ("MEAS", (0,)), ("REF", (10,))]:
        assert ask(command, *args).reason == "BUSY", (command, args)
    for command, args in [("ID", ()), ("STATUS", ()), ("POS", ()), ("SET", ("GAIN", 2)), ("GET", ("GAIN",))]:
        reply = ask(command, *args)
        assert reply.ok and reply.busy, (command, args)  # allowed while moving
    clock.t += 0.5 * (duration - rig.settle_time) / 2
    mid = [float(x) for x in ask("POS").data]
    assert 0 < mid[1] < 30 and 0 < mid[2] < 120
    clock.t += 0.5 * (duration - rig.settle_time) / 2 + 1e-9
    assert [float(x) for x in ask("POS").data] == pytest.approx([0, 30, 120, 30])
    assert ask("STATUS").busy  # settling
    clock.t += 0.5 * rig.settle_time
    assert not ask("STATUS").busy
    # STOP halfway: IDLE where the axes are.
    ask("MOVE", 0, 60, 120, 30)
    clock.t += 0.5 * rig.move_time(b, Pose.from_degrees(0, 60, 120, 30)) / 3
    stop = ask("STOP")
    assert stop.ok and not stop.busy
    stopped = [float(x) for x in ask("POS").data]
    assert 30 < stopped[1] < 60
    clock.t += 10
    assert [float(x) for x in ask("POS").data] == stopped
    # An exposure takes its time, scaled by the speed.
    ask("SET", "LAMP", "ON")
    before = clock.t
    ask("MEAS", 200)
    assert clock.t - before == pytest.approx(0.5 * 0.2)


def test_speed_zero_virtual_clock_and_drift(flat_table):
    sim, clock, ask = _rig(flat_table, speed=0.0, noise=False, drift=0.1)
    ask("HOME")
    ask("SET", "LAMP", "ON")
    first = float(ask("REF", 10).data[0])
    assert first == pytest.approx(DEFAULT_DARK + 10 * DEFAULT_LAMP * (1 + 0.1 * HOME_TIME / 3600), rel=1e-12)
    for _ in range(360):
        ask("MEAS", 10000)  # an hour of exposures on the virtual clock, no wall time
    assert sim.now() == pytest.approx(HOME_TIME + 0.01 + 3600)
    later = float(ask("REF", 10).data[0])
    hours = (HOME_TIME + 0.01 + 3600) / 3600
    assert later == pytest.approx(DEFAULT_DARK + 10 * DEFAULT_LAMP * (1 + 0.1 * hours), rel=1e-11)


def test_drop_and_corrupt_are_seeded_and_the_reply_is_cached(flat_table):
    sim, _, _ = _rig(flat_table, speed=0.0, drop_rate=0.5, corrupt_rate=0.02, seed=3)
    sent = [sim.handle(frame(f"{i % 100:02d} STATUS")) for i in range(400)]
    dropped = sum(r is None for r in sent)
    assert 150 < dropped < 250
    damaged = 0
    for r in sent:
        if r is not None:
            assert r.endswith(b"\n") and r.count(b"\n") == 1 and all(32 <= c < 127 for c in r[:-1])
            try:
                decode_reply(r)
            except ProtocolError:
                damaged += 1
    assert 0 < damaged < len(sent) - dropped
    # The same seed gives the same faults.
    again, _, _ = _rig(flat_table, speed=0.0, drop_rate=0.5, corrupt_rate=0.02, seed=3)
    assert [again.handle(frame(f"{i % 100:02d} STATUS")) for i in range(400)] == sent
    # A dropped HOME was executed: its retry gets the cached answer, HOME does not run twice.
    sim, _, _ = _rig(flat_table, speed=0.0, drop_rate=1.0)
    assert sim.handle(frame("05 HOME")) is None
    sim.drop_rate = 0.0
    home = decode_reply(sim.handle(frame("05 HOME")))
    assert home.ok and home.busy and home.message_id == 5
    assert sim.now() == HOME_TIME  # the virtual clock saw one homing, not two
    assert decode_reply(sim.handle(frame("06 STATUS"))).flags == Flag.LAMP_OFF


def test_the_home_pose_is_the_rig_models(flat_table, rig):
    data = rig.as_dict()
    data["home"] = [10.0, 20.0, -30.0, 40.0]
    other = RigModel.from_dict(data)
    sim, clock, ask = _rig(flat_table, speed=1.0, rig=other)
    assert [float(x) for x in ask("POS").data] == pytest.approx([10.0, 20.0, -30.0, 40.0])  # boots parked there
    assert ask("HOME").busy
    clock.t += HOME_TIME
    assert ask("MOVE", 0, 30, 120, 30).busy
    clock.t += other.move_time(other.home_pose, Pose.from_degrees(0, 30, 120, 30)) + 1e-6
    assert [float(x) for x in ask("POS").data] == pytest.approx([0.0, 30.0, 120.0, 30.0])
    home = ask("HOME")
    assert home.ok and home.busy
    clock.t += HOME_TIME
    assert [float(x) for x in ask("POS").data] == pytest.approx([10.0, 20.0, -30.0, 40.0])  # and homes there


def test_stall_happens_halfway_through_the_axis_profile(flat_table, rig):
    sim, clock, ask = _rig(flat_table, speed=1.0, stall_axis="LE")
    ask("HOME")
    clock.t += HOME_TIME
    ask("MOVE", 0, 40, 120, 30)
    axis = rig.axes[1]
    half = 0.5 * axis.travel_time(math.radians(40))
    clock.t += 0.99 * half
    status = ask("STATUS")
    assert status.busy and not status.flags & Flag.STALL
    clock.t += 0.02 * half
    status = ask("STATUS")
    assert not status.busy and status.flags & Flag.STALL
    assert float(ask("POS").data[1]) == pytest.approx(20)
    assert ask("MOVE", 0, 30, 120, 30).reason == "FAULT"
