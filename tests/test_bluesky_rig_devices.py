"""gonio.bluesky.rig_devices: ophyd-async devices over protocol v1 to the real simulator process.

Every test talks to ``gonio sim`` over a socket (no mocks): moves, readings
checked against the material's table (noise off), one MOVE for axes set
together, refusals before anything is sent, a stall and a dead link
surfacing as the exceptions ophyd-async users catch with gonio's
DeviceError as the cause, and a real Bluesky RunEngine driving the devices.
"""

from __future__ import annotations

import asyncio
import math

import pytest

pytest.importorskip("ophyd_async")
pytest.importorskip("bluesky")

from gonio.bluesky.errors import RigFaultError, RigRejectedError, RigTimeoutError
from gonio.bluesky.rig_devices import connect_rig
from gonio.devices.base import DeviceFault, DeviceTimeout, Pose
from gonio.devices.kinematics import cell_of_pose
from gonio.devices.serial_rig import POLL_INTERVAL_S
from gonio.devices.urls import DeviceUrlError
from gonio.reconstruction.materials import load_material
from gonio.sim.launch import simulator

MATERIAL = "glossy-plastic"

#: The fixture sim (one simulator process for the module).
pytest_plugins = ("bluesky_support",)


@pytest.fixture(scope="module")
def sim_url(sim):
    return sim


@pytest.fixture(scope="module")
def table():
    return load_material(MATERIAL).reshape(-1, 3)


def run(coro):
    return asyncio.run(coro)


def _count_moves(devices):
    """Wrap the link's driver's start_move to count the MOVEs sent (the real driver still moves the rig)."""
    driver = devices.link.driver
    real = driver.start_move
    calls = []

    def start_move(pose):
        calls.append(pose)
        return real(pose)

    driver.start_move = start_move
    return calls


@pytest.mark.parametrize("io", ["inline", "thread"])
def test_axes_move_together_and_the_detector_reads_the_table(sim_url, table, io):
    async def main():
        devices = await connect_rig(sim_url, io=io)
        try:
            assert devices.link.io == io
            assert devices.identity["model"] == "gonio-sim" and devices.identity["protocol"] == 1
            la, le, sa, se = devices.axes
            assert [await a.readback.get_value() for a in devices.axes] == [0.0, 0.0, 0.0, 30.0]  # homed
            assert await sa.low_limit.get_value() == -150.0 and await sa.high_limit.get_value() == 150.0
            moves = _count_moves(devices)
            await asyncio.gather(la.set(10.0), le.set(40.0), sa.set(-140.0), se.set(35.0))
            assert len(moves) == 1, "four axes set together are one MOVE"
            assert [await a.readback.get_value() for a in devices.axes] == [10.0, 40.0, -140.0, 35.0]
            await le.set(20.0)  # one axis: the others held at their targets
            assert moves[-1].degrees() == pytest.approx((10.0, 20.0, -140.0, 35.0))
            det = devices.detector
            await det.mode.set("sample")
            await det.trigger()
            before = await det.read()
            assert math.isnan(before["detector-reflectance_r"]["value"]), "no reflectance before a reference"
            await det.mode.set("reference")
            await det.trigger()
            ref = await det.read()
            assert ref["detector-counts_g"]["value"] == pytest.approx(100 + 10 * 5000)  # dark + exposure * lamp
            await det.mode.set("sample")
            await det.exposure_ms.set(20.0)
            await det.trigger()
            values = {key.split("-", 1)[1]: item["value"] for key, item in (await det.read()).items()}
            pose = Pose.from_degrees(10.0, 20.0, -140.0, 35.0)
            expected = table[cell_of_pose(pose)]
            rho = [values["reflectance_r"], values["reflectance_g"], values["reflectance_b"]]
            assert rho == pytest.approx(expected, rel=1e-9)
            assert all(values[f"sigma_{c}"] > 0 for c in "rgb")
            assert values["dark"] == 100.0 and values["full_well"] == 1e6 and values["gain"] == 1
            assert values["saturated"] is False
            assert det.last_reading.exposure_ms == 20.0
            await se.stop()  # STOP on a settled rig: the next move asks where the axes are
            assert devices.link.commanded is None
            await la.set(-10.0)
            assert [await a.readback.get_value() for a in devices.axes] == [-10.0, 20.0, -140.0, 35.0]
            location = await la.locate()
            assert location == {"setpoint": -10.0, "readback": -10.0}
        finally:
            devices.close()

    run(main())


def test_refusals_name_the_problem_and_send_nothing(sim_url):
    async def main():
        devices = await connect_rig(sim_url)
        try:
            la, le, sa, se = devices.axes
            moves = _count_moves(devices)
            with pytest.raises(RigRejectedError, match=r"sensor_azimuth 170 degrees is outside.*-150\.\.150") as info:
                await sa.set(170.0)
            assert isinstance(info.value, ValueError) and info.value.reason == "RANGE"
            assert not moves
            await asyncio.gather(la.set(0.0), le.set(30.0), sa.set(120.0), se.set(30.0))
            with pytest.raises(RigRejectedError, match="BLOCKED") as info:  # the sensor onto the light
                await asyncio.gather(sa.set(0.0), se.set(30.0))
            assert info.value.reason == "BLOCKED" and len(moves) == 1
            assert await sa.readback.get_value() == 120.0
            det = devices.detector
            await det.mode.set("dark")
            with pytest.raises(ValueError, match="mode 'dark' is not one of sample, reference"):
                await det.trigger()
            await det.mode.set("sample")
            await det.exposure_ms.set(0.0)
            with pytest.raises(ValueError, match=r"exposure 0.0 ms is outside \(0, 10000\]"):
                await det.trigger()
        finally:
            devices.close()

    run(main())


def test_a_stall_is_a_runtime_error_caused_by_gonios_device_fault():
    with simulator(MATERIAL, "--speed", "0", "--no-noise", "--stall-axis", "LE") as (_, url):
        async def main():
            devices = await connect_rig(url)
            try:
                with pytest.raises(RigFaultError, match="STALL") as info:
                    await devices.axes.light_elevation.set(45.0)
                assert isinstance(info.value, RuntimeError)
                assert isinstance(info.value.__cause__, DeviceFault) and info.value.device_error is info.value.__cause__
            finally:
                devices.close()

        run(main())


def test_a_silent_rig_is_a_timeout_error_caused_by_device_timeout():
    with simulator(MATERIAL, "--speed", "0", "--drop-rate", "1") as (_, url):
        with pytest.raises(RigTimeoutError) as info:
            run(connect_rig(url, reply_timeout=0.05))
        assert isinstance(info.value, TimeoutError) and isinstance(info.value.__cause__, DeviceTimeout)


def test_a_url_that_is_no_port_is_refused():
    with pytest.raises(DeviceUrlError, match="regular file"):
        run(connect_rig("/etc/passwd"))


def test_a_bluesky_runengine_drives_the_devices(sim_url):
    from bluesky import RunEngine
    from bluesky import plan_stubs as bps
    from bluesky.run_engine import call_in_bluesky_event_loop
    from bluesky.utils import FailedStatus

    engine = RunEngine(context_managers=[])
    devices = call_in_bluesky_event_loop(connect_rig(sim_url))
    try:
        la, le, sa, se = devices.axes
        det = devices.detector
        docs = []

        def plan():
            yield from bps.open_run()
            yield from bps.mv(det.mode, "reference")
            yield from bps.trigger_and_read([det], name="reference")
            yield from bps.mv(det.mode, "sample")
            for elevation in (20.0, 30.0, 40.0):
                yield from bps.mv(la, 0.0, le, elevation, sa, 120.0, se, 30.0)
                yield from bps.trigger_and_read([det, *devices.axes])
            yield from bps.close_run()

        engine(plan(), lambda name, doc: docs.append((name, doc)))
        events = [doc for name, doc in docs if name == "event"]
        assert len(events) == 4
        assert [e["data"]["light_elevation"] for e in events[1:]] == [20.0, 30.0, 40.0]
        assert all(e["data"]["detector-reflectance_r"] > 0 for e in events[1:])
        assert [name for name, _ in docs].count("descriptor") == 2  # the white reference in its own stream

        with pytest.raises(FailedStatus) as info:
            engine(bps.mv(sa, 175.0))
        assert isinstance(info.value.__cause__, RigRejectedError)
    finally:
        devices.close()


def test_a_stop_during_a_move_ends_it_where_the_axes_stopped():
    """A rig in real time (``--speed 1``) on a serial terminal, as hardware is: by default the exchanges run
    in the link's thread and a move is polled no faster than every 10 ms; the STOP goes out mid-move."""
    from ophyd_async.core import StoppedError

    with simulator(MATERIAL, "--speed", "1", "--no-noise", pty=True) as (_, path):
        async def main():
            devices = await connect_rig(path)  # homing takes 2 s in real time
            try:
                assert devices.link.io == "thread" and devices.link.driver.poll_interval == POLL_INTERVAL_S
                polls = []
                real_status = devices.link.driver.status
                devices.link.driver.status = lambda: polls.append(1) or real_status()
                la = devices.axes.light_azimuth
                t0 = asyncio.get_running_loop().time()
                status = la.set(170.0)  # about 2.4 s at 90 degrees/s
                await asyncio.sleep(0.4)
                await la.stop()
                with pytest.raises(StoppedError, match="was stopped"):
                    await status
                elapsed = asyncio.get_running_loop().time() - t0
                assert elapsed < 1.5, "the move was not cut short"
                assert 1 <= len(polls) <= elapsed / POLL_INTERVAL_S + 2, "polled faster than the protocol allows"
                stopped_at = (await devices.link.position_deg())[0]
                assert 0.0 < stopped_at < 170.0
                assert await la.readback.get_value() == stopped_at
                status = la.set(stopped_at - 5.0)  # a move after a STOP goes where asked
                await status
                assert await la.readback.get_value() == pytest.approx(stopped_at - 5.0)
                status = la.set(-170.0)
                await asyncio.sleep(0.3)
                await la.stop(success=True)  # a planned stop: the set ends without an error
                await status
                assert -170.0 < await la.readback.get_value() < stopped_at - 5.0
            finally:
                devices.close()

        run(main())
