"""``SerialRig`` byte for byte over a real link, without the simulator.

Each test states the exact request bytes every command must send and the
exact bytes the rig answers, through a :class:`~gonio.devices.link.SerialLink`
on a scripted peer behind a TCP socket (:class:`link_support.ScriptedPeer`):
the frames on the wire are checked, where ``test_serial_rig.py`` checks the
commands' parsing over a link in memory.
"""

from __future__ import annotations

import time

import pytest

from gonio.devices.base import DeviceError, DeviceFault, DeviceRejected, DeviceTimeout, Pose
from gonio.devices.protocol import Flag
from gonio.devices.serial_rig import ProtocolVersionError, SerialRig

from link_support import HELLO, ID_OK, REJECTS, ScriptedPeer, make, rep, req

# --------------------------------------------------------------------------- exact bytes


def test_every_command_sends_the_exact_bytes():
    peer, rig = make([
        (b">01 ID*F2\n", [ID_OK]),
        (b">02 MOVE 0 30 120 30*3E\n", [b"<02 RJ IDLE 0041 NOTHOMED*41\n"]),
        (b">03 HOME*54\n", [b"<03 OK BUSY 0041*9B\n"]),
        (b">04 STATUS*98\n", [b"<04 OK IDLE 0040*C0\n"]),
        (req("05 SET LAMP ON"), [rep("05 OK IDLE 0000")]),
        (req("06 GET GAIN"), [rep("06 OK IDLE 0000 1")]),
        (req("07 REF 10"), [rep("07 OK IDLE 0000 50100 50100 50100 100 1000000")]),
        (req("08 MOVE -45.5 12.25 134.5 60"), [rep("08 OK BUSY 0000")]),
        (req("09 STATUS"), [rep("09 OK BUSY 0000")]),
        (req("10 STATUS"), [rep("10 OK IDLE 0000")]),
        (req("11 MEAS 10"), [rep("11 OK IDLE 0000 2150.25 1873.5 1402.125 100 1000000")]),
        (req("12 POS"), [rep("12 OK IDLE 0000 -45.5 12.25 134.5 60")]),
        (req("13 STATUS"), [rep("13 OK IDLE 0010")]),
        (req("14 SET GAIN 4"), [rep("14 OK IDLE 0000")]),
        (req("15 MEAS 2.5"), [rep("15 OK IDLE 0000 1 2 3 0.5 1000000")]),
        (req("16 STOP"), [rep("16 OK IDLE 0000")]),
        (req("17 SET LAMP OFF"), [rep("17 OK IDLE 0040")]),
        (req("18 GET LAMP"), [rep("18 OK IDLE 0040 OFF")]),
        (req("19 RESET"), [rep("19 OK IDLE 0041")]),
    ])
    rig.connect()
    assert rig._info == {"model": "gonio-sim", "protocol": 1, "firmware": "0.1.0", "serial": "SIM-0001"}
    with pytest.raises(DeviceRejected) as refused:
        rig.move_to(Pose.from_degrees(0, 30, 120, 30), timeout=1)
    assert refused.value.reason == "NOTHOMED"
    assert "not homed: call home() first" in str(refused.value)
    rig.home(timeout=1)
    rig.set_lamp(True)
    ref = rig.reference(10)
    assert ref.counts == (50100, 50100, 50100) and ref.dark == 100 and ref.full_well == 1e6
    assert ref.exposure_ms == 10 and ref.gain == 1 and ref.flags == Flag.NONE
    rig.move_to(Pose.from_degrees(-45.5, 12.25, 134.5, 60), timeout=1)
    before = time.time()
    reading = rig.measure(10)
    assert reading.counts == (2150.25, 1873.5, 1402.125) and reading.dark == 100
    assert before <= reading.time <= time.time()
    assert rig.position().degrees() == pytest.approx((-45.5, 12.25, 134.5, 60), rel=1e-12)
    status = rig.status()
    assert not status.busy and status.homed and status.flags == Flag.SATURATED
    rig.set_gain(4)
    assert rig.measure(2.5).gain == 4
    rig.stop()
    rig.set_lamp(False)
    assert rig.lamp() is False
    rig.reset()
    peer.check(rig)


def test_identify_returns_the_id_fields():
    peer, rig = make([HELLO, (req("02 ID"), [rep("02 OK IDLE 0041 gonio-sim 1 0.1.0 SIM-0001")])])
    rig.connect()
    assert rig.identify() == {"model": "gonio-sim", "protocol": 1, "firmware": "0.1.0", "serial": "SIM-0001"}
    peer.check(rig)


# --------------------------------------------------------------------------- rejections, faults, timeouts


@pytest.mark.parametrize("reason, words", REJECTS)
def test_rj_reasons_become_device_rejected_with_the_reason(reason, words):
    peer, rig = make([HELLO, (req("02 MOVE 10 20 -170 30"), [rep(f"02 RJ IDLE 0000 {reason}")])])
    rig.connect()
    with pytest.raises(DeviceRejected) as refused:
        rig.move_to(Pose.from_degrees(10, 20, -170, 30), timeout=1)
    assert refused.value.reason == reason
    message = str(refused.value)
    assert words in message and f"RJ {reason}" in message and "MOVE to light azimuth 10" in message
    assert rig.stats["retries"] == 0
    peer.check(rig)


def test_a_stall_during_a_move_is_a_device_fault_naming_it():
    peer, rig = make([
        HELLO,
        (req("02 MOVE 0 30 120 30"), [rep("02 OK BUSY 0000")]),
        (req("03 STATUS"), [rep("03 OK BUSY 0000")]),
        (req("04 STATUS"), [rep("04 OK IDLE 0004")]),
    ])
    rig.connect()
    with pytest.raises(DeviceFault) as fault:
        rig.move_to(Pose.from_degrees(0, 30, 120, 30), timeout=1)
    assert fault.value.flags == Flag.STALL and "STALL" in str(fault.value)
    peer.check(rig)


class AlwaysBusyPeer(ScriptedPeer):
    """A rig whose axes never settle: BUSY to everything until it reads a STOP."""

    def _run(self):
        try:
            conn, _ = self.server.accept()
            conn.settimeout(5)
            for line in self._lines(conn):
                self.received.append(line)
                mid, command = line[1:line.index(b"*")].decode().split()[:2]
                data = " gonio-sim 1 0.1.0 SIM-0001" if command == "ID" else ""
                conn.sendall(rep(f"{mid} OK {'IDLE' if command in ('ID', 'STOP') else 'BUSY'} 0000{data}"))
                if command == "STOP":
                    break
            self.done = True
        except Exception as error:
            self.errors.append(repr(error))
        finally:
            self.server.close()


def test_a_move_that_does_not_end_in_time_is_stopped():
    peer = AlwaysBusyPeer([])
    rig = SerialRig(peer.url, reply_timeout=0.2, poll_interval=0.005)
    rig.connect()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="did not end in time; the axes were stopped"):
        rig.move_to(Pose.from_degrees(0, 30, 120, 30), timeout=0.1)
    assert 0.1 <= time.monotonic() - t0 < 1.0
    assert peer.received[1] == req("02 MOVE 0 30 120 30")
    assert b" STOP*" in peer.received[-1]
    peer.check(rig)


def test_a_wrong_protocol_version_is_refused():
    peer, rig = make([(req("01 ID"), [rep("01 OK IDLE 0041 gonio-sim 2 0.9.0 SIM-0001")])])
    with pytest.raises(ProtocolVersionError, match="speaks protocol version 2, this driver speaks version 1"):
        rig.connect()
    assert not rig.is_open
    assert isinstance(ProtocolVersionError("x"), DeviceError)
    peer.check(rig)


def test_a_version_2_rig_with_another_id_layout_is_refused_as_such():
    peer, rig = make([(req("01 ID"), [rep("01 OK IDLE 0041 acme-gonio 2 fw3.1 SN-9 extra-field")])])
    with pytest.raises(ProtocolVersionError, match=r"acme-gonio, firmware fw3.1\) speaks protocol version 2"):
        rig.connect()
    peer.check(rig)

