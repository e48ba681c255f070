"""``SerialRig``'s commands over a link in memory: what each sends, how its reply is parsed and judged.

Each test scripts the request and reply words (``link_support.ScriptedLink``,
PyMeasure's ``expected_protocol`` style), so no port, thread or time-out is
involved: the frames on the wire are ``test_serial_rig_protocol.py``'s and
the link's handling of them ``test_link.py``'s.
"""

from __future__ import annotations

import math

import pytest

from gonio.devices import serial_rig as sr
from gonio.devices.base import DeviceConnectionError, DeviceFault, DeviceRejected, DeviceTimeout, Pose, Status
from gonio.devices.link import SerialLink
from gonio.devices.protocol import Flag, Reply
from gonio.devices.rig_model import RigModel
from gonio.devices.serial_rig import ProtocolVersionError, SerialRig

from link_support import REJECTS, ScriptedLink, expected_protocol

ID = ("ID", "OK IDLE 0041 gonio-sim 1 0.1.0 SIM-0001")
INFO = {"model": "gonio-sim", "protocol": 1, "firmware": "0.1.0", "serial": "SIM-0001"}


def reply(*data, ok=True):
    return Reply(1, ok, False, Flag.NONE, tuple(data))


# --------------------------------------------------------------------------- building a rig on a link


def test_a_url_builds_a_serial_link_with_the_options():
    rig = SerialRig("loop://", reply_timeout=0.3, retries=5, reconnect_attempts=1, confirm=True)
    assert isinstance(rig.link, SerialLink) and rig.url == "loop://" and repr(rig) == "SerialRig('loop://')"
    link = rig.link
    assert (link.reply_timeout, link.retries, link.reconnect_attempts, link.confirm) == (0.3, 5, 1, "always")
    assert rig.stats is link.stats and not rig.is_open
    with pytest.raises(ValueError, match="reply_timeout"):
        SerialRig("loop://", reply_timeout=0)
    with pytest.raises(ValueError, match="confirm"):
        SerialRig("loop://", confirm="sometimes")


def test_a_rig_over_a_given_link():
    link = ScriptedLink([ID])
    rig = SerialRig.over(link, poll_interval=0.01)
    assert rig.link is link and rig.poll_interval == 0.01 and rig.stats is link.stats
    assert rig.connect() is rig and rig.is_open and rig._info == INFO
    rig.close()
    assert not rig.is_open
    assert SerialRig(link=link).link is link
    with pytest.raises(TypeError, match="a url or a link"):
        SerialRig()
    with pytest.raises(TypeError, match="a url or a link"):
        SerialRig("loop://", link=link)


def test_a_closed_link_refuses_commands():
    rig = SerialRig.over(ScriptedLink([]))
    with pytest.raises(DeviceConnectionError, match="call connect"):
        rig.status()


# --------------------------------------------------------------------------- identify and the protocol version


def test_identify_returns_a_copy_of_the_id_fields():
    with expected_protocol([ID, ID]) as rig:
        rig.connect()
        info = rig.identify()
        assert info == INFO
        info["model"] = "changed"
        assert rig._info == INFO


@pytest.mark.parametrize("data, protocol", [
    ("gonio-sim 2 0.9.0 SIM-0001", 2),
    ("acme-gonio 2 fw3.1 SN-9 extra-field", 2),
    ("acme-gonio v2", "v2"),
])
def test_another_protocol_version_is_refused_and_the_link_closed(data, protocol):
    link = ScriptedLink([("ID", f"OK IDLE 0041 {data}")])
    rig = SerialRig.over(link)
    with pytest.raises(ProtocolVersionError, match=f"speaks protocol version {protocol}, this driver speaks version 1"):
        rig.connect()
    assert not link.is_open and not link.script


def test_a_version_1_id_reply_of_the_wrong_shape_is_damaged():
    with expected_protocol([("ID", "OK IDLE 0041 gonio-sim 1 0.1.0"), ID]) as rig:
        rig.connect()
    assert rig.stats["damaged"] == 1 and rig._info == INFO
    link = ScriptedLink([("ID", "OK IDLE 0041 gonio-sim 1")])
    with pytest.raises(DeviceTimeout, match="damaged reply data"):
        SerialRig.over(link).connect()
    assert not link.is_open


# --------------------------------------------------------------------------- homing and moving


def test_home_waits_until_idle_and_homed():
    with expected_protocol([("HOME", "OK BUSY 0043"), ("STATUS", "OK BUSY 0003"), ("STATUS", "OK IDLE 0000")]) as rig:
        rig.home(timeout=1)   # a LIMIT latched before homing is what HOME clears


def test_home_refused_as_busy_waits_for_the_running_move_then_homes():
    # a move an earlier host left running: the rig refuses HOME until it ends
    with expected_protocol([("HOME", "RJ BUSY 0000 BUSY"), ("STATUS", "OK BUSY 0000"), ("STATUS", "OK IDLE 0000"),
                            ("HOME", "OK BUSY 0001"), ("STATUS", "OK IDLE 0000")]) as rig:
        rig.home(timeout=1)


def test_home_refused_for_another_reason_is_device_rejected():
    with expected_protocol([("HOME", "RJ IDLE 0008 FAULT")]) as rig:
        with pytest.raises(DeviceRejected) as refused:
            rig.home(timeout=1)
    assert refused.value.reason == "FAULT"


@pytest.mark.parametrize("flags, words", [("0004", "STALL"), ("0002", "LIMIT")])
def test_home_ending_with_a_fault_is_a_device_fault(flags, words):
    with expected_protocol([("HOME", "OK BUSY 0001"), ("STATUS", f"OK IDLE {flags}")]) as rig:
        with pytest.raises(DeviceFault, match=f"fault {words} while homing") as fault:
            rig.home(timeout=1)
    assert fault.value.flags == Flag(int(flags, 16))


def test_home_ending_not_homed_is_a_device_fault():
    with expected_protocol([("HOME", "OK BUSY 0001"), ("STATUS", "OK IDLE 0001")]) as rig:
        with pytest.raises(DeviceFault, match="still reports NOT_HOMED"):
            rig.home(timeout=1)


def test_a_home_that_does_not_end_in_time_is_stopped():
    with expected_protocol([("HOME", "OK BUSY 0001"), ("STOP", "OK IDLE 0001")]) as rig:
        with pytest.raises(DeviceTimeout, match="homing did not end in time; the axes were stopped"):
            rig.home(timeout=-1)


def test_move_sends_degrees_and_remembers_the_pose():
    pose = Pose.from_degrees(-45.5, 12.25, 134.5, 60)
    with expected_protocol([
        ("MOVE -45.5 12.25 134.5 60", "OK BUSY 0000"), ("STATUS", "OK BUSY 0000"), ("STATUS", "OK IDLE 0000"),
    ]) as rig:
        rig.move_to(pose, timeout=1)
    assert rig._position == pose


def test_move_without_a_timeout_asks_the_position_once_for_the_rig_model():
    model = RigModel.default()
    a, b = Pose.from_degrees(0, 30, 120, 30), Pose.from_degrees(10, 30, 120, 30)
    with expected_protocol([
        ("POS", "OK IDLE 0000 0 30 120 30"),
        ("MOVE 10 30 120 30", "OK BUSY 0000"), ("STATUS", "OK IDLE 0000"),
        ("MOVE 0 30 120 30", "OK BUSY 0000"), ("STATUS", "OK IDLE 0000"),   # from the pose it remembered
    ], rig=model) as rig:
        rig.move_to(b)
        rig.move_to(a)
    assert rig.rig is model


@pytest.mark.parametrize("flags, name", [("0004", "STALL"), ("0002", "LIMIT"), ("0008", "LAMP_FAULT")])
def test_a_fault_flag_during_a_move_is_a_device_fault(flags, name):
    with expected_protocol([("MOVE 0 30 120 30", "OK BUSY 0000"), ("STATUS", f"OK IDLE {flags}")]) as rig:
        with pytest.raises(DeviceFault) as fault:
            rig.move_to(Pose.from_degrees(0, 30, 120, 30), timeout=1)
    assert fault.value.flags == Flag[name] and f"fault {name} while moving to 0 30 120 30" in str(fault.value)
    assert "call reset() and home()" in str(fault.value)
    assert rig._position is None


def test_a_fault_already_in_the_move_reply_is_a_device_fault():
    with expected_protocol([("MOVE 0 30 120 30", "OK BUSY 0004")]) as rig:
        with pytest.raises(DeviceFault, match="an axis stopped short of its target"):
            rig.move_to(Pose.from_degrees(0, 30, 120, 30), timeout=1)


def test_move_needs_a_pose():
    with expected_protocol([]) as rig:
        with pytest.raises(TypeError, match="needs a Pose"):
            rig.move_to(None)


# --------------------------------------------------------------------------- readings


def test_measure_and_reference_parse_the_counts_and_ask_the_gain_once():
    with expected_protocol([
        ("GET GAIN", "OK IDLE 0000 2"),
        ("MEAS 10", "OK IDLE 0010 2150.25 1873.5 1402.125 100 1000000"),
        ("REF 2.5", "OK IDLE 0000 50100 50100 50100 100 1000000"),
    ]) as rig:
        reading = rig.measure(10)
        ref = rig.reference(2.5)
    assert reading.counts == (2150.25, 1873.5, 1402.125) and reading.dark == 100 and reading.full_well == 1e6
    assert reading.exposure_ms == 10 and reading.gain == 2 and reading.saturated and reading.time > 0
    assert ref.counts == (50100, 50100, 50100) and ref.gain == 2 and not ref.saturated
    assert rig.link.sent[1:] == [("MEAS 10", 0.01), ("REF 2.5", 0.0025)]   # the exposure is waited for


@pytest.mark.parametrize("exposure", [0, -1, math.nan, math.inf])
def test_a_bad_exposure_is_refused_before_anything_is_sent(exposure):
    with expected_protocol([]) as rig:
        with pytest.raises(ValueError, match="must be a positive number"):
            rig.measure(exposure)


@pytest.mark.parametrize("data", [
    "1 2 3 100",                     # four words
    "1 2 3 100 1000000 7",           # six
    "1 2 x 100 1000000",             # not a number
    "1 2 nan 100 1000000",           # not finite
    "1 2 3000000 100 1000000",       # above full well
    "1 2 -3 100 1000000",            # negative
    "1 2 3 2000000 1000000",         # dark above full well
    "1 2 3 0 0",                     # no full well
])
def test_a_reading_that_makes_no_sense_is_damaged_and_asked_again(data):
    with expected_protocol([
        ("GET GAIN", "OK IDLE 0000 1"),
        ("MEAS 10", f"OK IDLE 0000 {data}"),
        ("MEAS 10", "OK IDLE 0000 5 6 7 1 1000"),
    ]) as rig:
        assert rig.measure(10).counts == (5, 6, 7)
    assert rig.stats["damaged"] == 1 and rig.stats["retries"] == 1


@pytest.mark.parametrize("data, named", [
    ("1 2 -3 100 1000000", r"count B -3 is outside 0\.\.FULLWELL 1e\+06"),
    ("1 nan 3 100 1000000", r"data word 2 'nan' is not a finite number"),
    ("1 2 3 100 -inf", r"data word 5 '-inf' is not a finite number"),
    ("1 2 3 -5 1000000", r"dark level -5 is outside 0\.\.FULLWELL"),
])
def test_a_faulty_count_that_never_comes_right_is_named_in_the_error(data, named):
    """A sensor that keeps sending a bad count: the request goes again, then a DeviceTimeout names the value."""
    with expected_protocol([("GET GAIN", "OK IDLE 0000 1"), ("MEAS 10", f"OK IDLE 0000 {data}")]) as rig:
        with pytest.raises(DeviceTimeout, match=r"no valid reply to MEAS \(exposure 10 ms\).*last: damaged reply "
                                                r"data \(" + named):
            rig.measure(10)
    assert rig.stats["damaged"] >= 1


def test_a_reading_that_never_makes_sense_names_the_request():
    with expected_protocol([("GET GAIN", "OK IDLE 0000 1"), ("MEAS 10", "OK IDLE 0000 1 2")]) as rig:
        with pytest.raises(DeviceTimeout, match=r"no valid reply to MEAS \(exposure 10 ms\)"):
            rig.measure(10)


# --------------------------------------------------------------------------- lamp, gain, status, position


def test_lamp_and_gain():
    with expected_protocol([
        ("SET LAMP ON", "OK IDLE 0000"), ("GET LAMP", "OK IDLE 0000 ON"),
        ("SET LAMP OFF", "OK IDLE 0040"), ("GET LAMP", "OK IDLE 0040 OFF"),
        ("SET GAIN 4", "OK IDLE 0000"),
        ("MEAS 1", "OK IDLE 0000 1 2 3 0 10"),   # the gain set is known: no GET GAIN
    ]) as rig:
        rig.set_lamp(True)
        assert rig.lamp() is True
        rig.set_lamp(False)
        assert rig.lamp() is False
        rig.set_gain(4)
        assert rig.gain() == 4 and rig.measure(1).gain == 4


@pytest.mark.parametrize("gain", [0, 3, 16, 1.5])
def test_a_gain_the_rig_does_not_have_is_refused_before_anything_is_sent(gain):
    with expected_protocol([]) as rig:
        with pytest.raises(ValueError, match="is not one of 1, 2, 4, 8"):
            rig.set_gain(gain)


@pytest.mark.parametrize("command, bad, good, call", [
    ("GET GAIN", "3", "8", lambda rig: rig.gain() == 8),
    ("GET GAIN", "1 2", "8", lambda rig: rig.gain() == 8),
    ("GET LAMP", "MAYBE", "ON", lambda rig: rig.lamp() is True),
    ("GET LAMP", "", "OFF", lambda rig: rig.lamp() is False),
    ("POS", "1 2 3", "1 2 3 4", lambda rig: rig.position().degrees() == pytest.approx((1, 2, 3, 4))),
    ("POS", "1 2 3 inf", "1 2 3 4", lambda rig: rig.position().degrees() == pytest.approx((1, 2, 3, 4))),
])
def test_a_reply_that_makes_no_sense_is_damaged_and_asked_again(command, bad, good, call):
    with expected_protocol([(command, f"OK IDLE 0000 {bad}".strip()), (command, f"OK IDLE 0000 {good}")]) as rig:
        assert call(rig)
    assert rig.stats["damaged"] == 1


def test_status_and_position():
    with expected_protocol([
        ("STATUS", "OK BUSY 0011"),
        ("POS", "OK BUSY 0000 -45.5 12.25 134.5 60"),   # moving: not remembered
        ("POS", "OK IDLE 0000 -45.5 12.25 134.5 60"),
    ]) as rig:
        status = rig.status()
        assert status == Status(True, Flag.NOT_HOMED | Flag.SATURATED) and not status.homed
        assert rig.position().degrees() == pytest.approx((-45.5, 12.25, 134.5, 60), rel=1e-12)
        assert rig._position is None
        pose = rig.position()
        assert rig._position == pose


def test_stop_forgets_the_position_and_reset_also_the_gain():
    script = [("SET GAIN 8", "OK IDLE 0000"), ("STOP", "OK IDLE 0000"), ("RESET", "OK IDLE 0041")]
    with expected_protocol(script) as rig:
        rig.set_gain(8)
        rig._position = Pose.from_degrees(1, 2, 3, 4)
        rig.stop()
        assert rig._position is None
        rig.reset()
        assert rig.gain() == 1   # the power-up gain: not asked


# --------------------------------------------------------------------------- rejects


@pytest.mark.parametrize("reason, words", [*REJECTS, ("WHATEVER", "reason WHATEVER")])
def test_a_rejected_move_is_device_rejected_with_the_reason(reason, words):
    with expected_protocol([("MOVE 10 20 -170 30", f"RJ IDLE 0000 {reason}")]) as rig:
        rig._position = before = Pose.from_degrees(0, 30, 120, 30)
        with pytest.raises(DeviceRejected) as refused:
            rig.move_to(Pose.from_degrees(10, 20, -170, 30), timeout=1)
    assert refused.value.reason == reason
    message = str(refused.value)
    assert words in message and f"RJ {reason}" in message
    assert ("scripted:// refused MOVE to light azimuth 10, elevation 20, sensor azimuth -170, elevation 30 "
            "(degrees)") in message
    assert rig._position == before   # a refused move leaves the axes where they were


@pytest.mark.parametrize("command, call", [
    ("MEAS 10", lambda rig: rig.measure(10)), ("REF 10", lambda rig: rig.reference(10)),
    ("SET LAMP ON", lambda rig: rig.set_lamp(True)), ("HOME", lambda rig: rig.home(1)),
])
def test_every_command_turns_a_reject_into_device_rejected(command, call):
    with expected_protocol([(command, "RJ IDLE 0008 FAULT")]) as rig:
        rig._gain = 1
        with pytest.raises(DeviceRejected, match=r"\(RJ FAULT\)") as refused:
            call(rig)
    assert refused.value.reason == "FAULT"
    if command.startswith(("MEAS", "REF")):
        assert f"{command[:4].strip()} (exposure 10 ms)" in str(refused.value)


def test_a_reject_without_a_reason():
    with expected_protocol([("STOP", "RJ IDLE 0000")]) as rig:
        with pytest.raises(DeviceRejected, match=r"reason \? \(RJ \?\)"):
            rig.stop()


# --------------------------------------------------------------------------- the parse functions


def test_the_parse_functions():
    assert sr._parse_id(reply("m", "1", "fw", "sn")) == {"model": "m", "protocol": 1, "firmware": "fw", "serial": "sn"}
    assert sr._parse_id(reply("m", "7")) == {"model": "m", "protocol": 7, "firmware": "?", "serial": "?"}
    assert sr._parse_reading(reply("1", "2", "3", "0.5", "10")) == (1, 2, 3, 0.5, 10)
    assert sr._parse_pose(reply("1", "-2", "3e1", "0")) == (1, -2, 30, 0)
    assert sr._parse_gain(reply("8")) == 8 and isinstance(sr._parse_gain(reply("2.0")), int)
    assert sr._parse_lamp(reply("ON")) is True and sr._parse_lamp(reply("OFF")) is False
    for parse, data in [(sr._parse_id, ("m", "1", "fw")), (sr._parse_reading, ("1", "2", "3", "11", "10")),
                        (sr._parse_pose, ("1", "2", "3", "nan")), (sr._parse_gain, ("0",)),
                        (sr._parse_lamp, ("on",))]:
        with pytest.raises(ValueError):
            parse(reply(*data))
