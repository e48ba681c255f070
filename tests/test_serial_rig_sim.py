"""``SerialRig`` against the real simulator process (``gonio sim``), over a TCP socket and a pty.

Every simulator runs at ``--speed 0`` (moves and exposures take no wall
time).  With ``--no-noise`` a reading is exact, so the reflectance the host
computes from it (protocol.md section 6) must equal the material's table
value at the cell the pose measures (``RigModel.cell_of_pose``) to 1e-9
relative: any wrong reading the driver let through would show.  The
simulators are started together, in parallel, once for the module.
"""

from __future__ import annotations

import datetime
import random
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from gonio.devices.base import DeviceFault, DeviceRejected, Pose
from gonio.devices.calibration import Calibration, reflectance
from gonio.devices.kinematics import cos_theta_i
from gonio.devices.rig_model import RigModel
from gonio.devices.serial_rig import SerialRig
from gonio.reconstruction.merl import read_merl
from gonio.sim.launch import start_simulator, stop_simulator

MATERIAL = "glossy-plastic"
RTOL = 1e-9
EXPOSURE_MS = 1.0

#: name -> (extra ``gonio sim`` arguments, pty?)
SIMULATORS = {
    "socket": (("--no-noise",), False),
    "pty": (("--no-noise",), True),
    "noisy-line": (("--no-noise", "--corrupt-rate", "0.05", "--drop-rate", "0.05", "--seed", "7"), False),
    "disconnecting": (("--no-noise", "--disconnect-after", "20"), False),
    "stalling": (("--stall-axis", "LA", "--stall-after", "2"), False),
}


@pytest.fixture(scope="module")
def material_file(glossy_plastic_file):
    """The simulators' material as a MERL table (conftest's, written once per session)."""
    assert MATERIAL == "glossy-plastic"
    return glossy_plastic_file


@pytest.fixture(scope="module")
def table(material_file):
    """The table the simulators serve, as they read it: ``(cells, 3)``."""
    return read_merl(material_file).reshape(-1, 3)


@pytest.fixture(scope="module")
def sims(material_file):
    """Every simulator of :data:`SIMULATORS`, started in parallel: name -> address."""
    def start(item):
        name, (args, pty) = item
        return name, start_simulator(material_file, "--speed", "0", *args, pty=pty)

    with ThreadPoolExecutor(len(SIMULATORS)) as pool:
        started = dict(pool.map(start, SIMULATORS.items()))
    yield {name: url for name, (_, url) in started.items()}
    for proc, _ in started.values():
        stop_simulator(proc)
        proc.stderr_log.close()


@pytest.fixture(scope="module")
def model():
    return RigModel.default()


def measurable_poses(model, table, count, seed=0, exposure_ms=EXPOSURE_MS):
    """Reachable poses (random) whose cell has a clear, unsaturated signal in every channel."""
    rnd = random.Random(seed)
    poses = []
    while len(poses) < count:
        pose = Pose.from_degrees(rnd.uniform(-180, 180), rnd.uniform(0, 75), rnd.uniform(-150, 150),
                                 rnd.uniform(0, 75))
        if model.check_pose(pose) is not None:
            continue
        rho = table[model.cell_of_pose(pose)]
        signal = 5000 * exposure_ms * cos_theta_i(pose) * rho  # the simulator's lamp, gain 1
        if np.all(signal > 10) and np.all(signal < 5e5):
            poses.append((pose, rho))
    return poses


def assert_reflectance(reading, calibration, pose, rho):
    got = reflectance(reading, calibration, cos_theta_i(pose))
    np.testing.assert_allclose(got, rho, rtol=RTOL, atol=0)


def test_a_reference_with_a_target_is_read_again_to_that_share_of_full_well(sims, model, table):
    with SerialRig(sims["socket"]) as rig:
        rig.reset()
        rig.home()
        plain = Calibration.take(rig, 10.0)
        assert plain.exposure_ms == 10.0 and max(plain.signal) == pytest.approx(50_000)  # 5000 counts / ms
        to_half = Calibration.take(rig, 10.0, dark=True, target=0.5, max_exposure_ms=1000.0)
        assert to_half.exposure_ms == pytest.approx(100.0, abs=0.02) and to_half.dark is not None
        assert max(to_half.reference.counts) == pytest.approx(100 + 0.5 * (1e6 - 100), rel=1e-6)
        capped = Calibration.take(rig, 10.0, target=0.5, max_exposure_ms=40.0)
        assert capped.exposure_ms == 40.0
        near = Calibration.take(rig, 80.0, target=0.5, max_exposure_ms=1000.0)
        assert near.exposure_ms == 80.0                  # not worth a second reference: within 1.5x
        # readings are rescaled to it: the same reflectance as with a reference at their own exposure
        ((pose, _),) = measurable_poses(model, table, 1, seed=3, exposure_ms=10.0)
        rig.move_to(pose)
        reading = rig.measure(10.0)
        np.testing.assert_allclose(reflectance(reading, to_half, cos_theta_i(pose), rescale=True),
                                   reflectance(reading, plain, cos_theta_i(pose)), rtol=1e-9)


# --------------------------------------------------------------------------- a clean rig, socket and pty


@pytest.mark.parametrize("transport", ["socket", "pty"])
def test_connect_identify_home_move_measure(sims, model, table, transport, tmp_path):
    log = tmp_path / "rig.log"
    with SerialRig(sims[transport], transcript=log) as rig:
        info = rig.identify()
        assert info["model"] == "gonio-sim" and info["protocol"] == 1 and info["serial"].startswith("SIM-")
        rig.reset()  # whatever an earlier test left: not homed, lamp off, gain 1
        assert not rig.status().homed
        with pytest.raises(DeviceRejected) as refused:
            rig.move_to(Pose.from_degrees(0, 30, 120, 30))
        assert refused.value.reason == "NOTHOMED" and "call home() first" in str(refused.value)
        rig.home()
        status = rig.status()
        assert status.homed and not status.busy and not status.faults
        calibration = Calibration.take(rig, EXPOSURE_MS, dark=True)
        assert calibration.gain == 1 and np.all(np.abs(calibration.dark_residual) == 0)
        for pose, rho in measurable_poses(model, table, 5, seed=1):
            rig.move_to(pose)
            assert rig.position().degrees() == pytest.approx(pose.degrees(), rel=1e-9, abs=1e-9)
            reading = rig.measure(EXPOSURE_MS)
            assert not reading.saturated and reading.exposure_ms == EXPOSURE_MS
            assert_reflectance(reading, calibration, pose, rho)
    lines = log.read_text().splitlines()
    exchanged = [line for line in lines if " TX " in line or " RX " in line]
    assert len(exchanged) >= 30
    assert any(" TX b'>" in line and "MEAS 1*" in line for line in exchanged)
    for line in exchanged:
        stamp, direction, data = line.split(" ", 2)
        datetime.datetime.fromisoformat(stamp)
        assert direction in ("TX", "RX") and data.startswith("b'")


@pytest.mark.parametrize("transport", ["socket", "pty"])
def test_out_of_range_and_blocked_poses_are_refused(sims, transport):
    with SerialRig(sims[transport]) as rig:
        rig.home()
        with pytest.raises(DeviceRejected) as refused:
            rig.move_to(Pose.from_degrees(0, 85, 120, 30))  # light elevation beyond 80
        assert refused.value.reason == "RANGE" and "outside its accepted range" in str(refused.value)
        with pytest.raises(DeviceRejected) as refused:
            rig.move_to(Pose.from_degrees(10, 30, 10, 33))  # arms 3 degrees apart: the sensor shadows the light
        assert refused.value.reason == "BLOCKED" and "shadow the light" in str(refused.value)
        rig.move_to(Pose.from_degrees(10, 30, -120, 30))    # and the rig still moves afterwards
        assert not rig.status().busy


def test_calibration_round_trip_gives_the_table_value(sims, model, table):
    """Reflectance of grid cells (posed by the planner) equals the table, also at another gain."""
    rng = np.random.default_rng(3)
    lit = np.flatnonzero(np.all(table > 0, axis=1))
    with SerialRig(sims["socket"]) as rig:
        rig.home()
        for gain in (1, 4):
            rig.set_gain(gain)
            calibration = Calibration.take(rig, EXPOSURE_MS)
            done = 0
            for cell in rng.choice(lit, 200, replace=False).tolist():
                pose = model.pose_for_cell(cell)
                if pose is None:  # no phi_h reaches this cell on the reference rig
                    continue
                assert model.cell_of_pose(pose) == cell
                rho = table[cell]
                signal = 5000 * EXPOSURE_MS * gain * cos_theta_i(pose) * rho
                if not (np.all(signal > 10) and np.all(signal < 5e5)):
                    continue
                rig.move_to(pose)
                assert_reflectance(rig.measure(EXPOSURE_MS), calibration, pose, rho)
                done += 1
                if done == 4:
                    break
            assert done == 4
        rig.set_gain(1)


# --------------------------------------------------------------------------- faults


def test_a_noisy_line_never_gives_a_wrong_reading(sims, model, table):
    """--corrupt-rate 0.05 --drop-rate 0.05: 300 move + measure cycles, every reading exact.

    The simulator's corrupt rate is per *byte*: 5 % damages about 97 % of the
    ~65-byte MEAS replies (and of those, about 1 in 256 keeps a matching
    checksum), so the driver needs many more retries than its default and
    its confirmation of replies (two copies must agree) to never take a
    damaged number.
    """
    poses = measurable_poses(model, table, 300, seed=2)
    with SerialRig(sims["noisy-line"], retries=2000, reply_timeout=0.003) as rig:
        rig.home()
        calibration = Calibration.take(rig, EXPOSURE_MS)
        for pose, rho in poses:
            rig.move_to(pose)
            assert_reflectance(rig.measure(EXPOSURE_MS), calibration, pose, rho)
        assert rig.stats["damaged"] > 1000 and rig.stats["timeouts"] > 50


def test_the_driver_reconnects_transparently(sims, model, table):
    """--disconnect-after 20: the simulator drops the connection every 20 requests."""
    with SerialRig(sims["disconnecting"], reconnect_backoff=0.01) as rig:
        rig.home()
        calibration = Calibration.take(rig, EXPOSURE_MS)
        for pose, rho in measurable_poses(model, table, 30, seed=4):
            rig.move_to(pose)
            assert_reflectance(rig.measure(EXPOSURE_MS), calibration, pose, rho)
        assert rig.stats["reconnects"] >= 4
        assert rig.stats["reconnects"] == rig.stats["disconnects"]


def test_a_stall_is_a_device_fault_naming_it(sims):
    """--stall-axis LA --stall-after 2: the third move of the light azimuth stalls halfway."""
    poses = [Pose.from_degrees(a, 30, 120, 30) for a in (10, 20, 40, 60)]
    with SerialRig(sims["stalling"]) as rig:
        rig.home()
        rig.move_to(poses[0])
        rig.move_to(poses[1])
        with pytest.raises(DeviceFault) as fault:
            rig.move_to(poses[2])
        assert "STALL" in fault.value.flags.names() and "STALL" in str(fault.value)
        assert rig.position().degrees()[0] == pytest.approx(30)  # stopped halfway from 20 to 40
        with pytest.raises(DeviceRejected) as refused:
            rig.move_to(poses[3])
        assert refused.value.reason == "FAULT"
        rig.home()  # clears STALL
        rig.move_to(poses[3])
        assert not rig.status().faults


def test_homing_waits_for_a_move_a_host_left_running(material_file):
    """A host that dies mid-move leaves the rig BUSY, and the rig refuses HOME while BUSY: the next host's
    home() waits for that move to end, then homes (a killed fly scan resumed in a new process met this)."""
    proc, url = start_simulator(material_file, "--speed", "0.5", "--no-noise")  # a long move takes ~1 s
    try:
        with SerialRig(url) as first:
            first.home()
            first.start_move(Pose.from_degrees(170, 70, -140, 70))
            assert first.status().busy
        with SerialRig(url) as second:
            assert second.status().busy  # the first host's move goes on without it
            second.home()
            status = second.status()
            assert not status.busy and status.homed and not status.faults
    finally:
        stop_simulator(proc)
        proc.stderr_log.close()


def test_status_is_polled_at_once_then_no_faster_than_the_protocol_allows(sims, material_file):
    """The first STATUS follows a MOVE at once (a simulator at --speed 0 is done by then: one poll, no wait);
    while the rig stays BUSY, the polls are at least ``POLL_INTERVAL_S`` apart, as protocol section 5 asks of
    a host on hardware (a local simulator answers in well under a millisecond, so polling flat out would send
    hundreds more)."""
    import time

    from gonio.devices.serial_rig import POLL_INTERVAL_S

    with SerialRig(sims["socket"]) as rig:
        assert rig.poll_interval == POLL_INTERVAL_S
        rig.home()
        rig.move_to(Pose.from_degrees(40, 30, -60, 30))
        before = rig.stats["requests"]
        rig.move_to(Pose.from_degrees(50, 30, -50, 30))
        assert rig.stats["requests"] - before == 2  # MOVE, then one STATUS: IDLE
    proc, url = start_simulator(material_file, "--speed", "0.2", "--no-noise")  # a rig second lasts 0.2 s
    try:
        with SerialRig(url) as rig:
            rig.home()
            rig.position()
            before, start = rig.stats["requests"], time.monotonic()
            rig.move_to(Pose.from_degrees(160, 70, -140, 70))
            wall = time.monotonic() - start
            polls = rig.stats["requests"] - before - 1
            assert wall > 0.1  # the move took time: it was polled while BUSY
            assert 2 <= polls <= wall / POLL_INTERVAL_S + 2
    finally:
        stop_simulator(proc)
        proc.stderr_log.close()
    with pytest.raises(ValueError, match="poll_interval"):
        SerialRig(sims["socket"], poll_interval=-1)
