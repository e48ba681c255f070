"""gonio.bluesky.sim_optics under a real Bluesky RunEngine: ophyd-async SimMotors and gonio's optics.

The detector's numbers are checked against the material's table at the pose
the motors reached (noise off), a pose the rig cannot reach is refused by the
detector (no reading there), and a RunEngine pause and resume in the middle
of a scan with a checkpoint after each point's reading gives each point's
event exactly once (the RunEngine stops the SimMotors on the pause and the
plan goes on from the checkpoint).
"""

from __future__ import annotations

import pytest

pytest.importorskip("ophyd_async")
pytest.importorskip("bluesky")

from bluesky import Msg, RunEngine
from bluesky import plan_stubs as bps
from bluesky.run_engine import call_in_bluesky_event_loop
from bluesky.utils import FailedStatus, RunEngineInterrupted

from gonio.bluesky.errors import RigRejectedError
from gonio.bluesky.sim_optics import sim_motor_class, sim_optics_rig
from gonio.devices.base import Pose
from gonio.devices.kinematics import cell_of_pose
from gonio.reconstruction.materials import builtin_table

MATERIAL = "glossy-plastic"
POSES = [(0.0, e, 120.0, 30.0) for e in (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)]


@pytest.fixture(scope="module")
def engine():
    return RunEngine(context_managers=[])


@pytest.fixture(scope="module")
def devices(engine):
    return call_in_bluesky_event_loop(sim_optics_rig(MATERIAL))


def scan(devices, poses, pause_after=None):
    det = devices.detector
    axes = list(devices.axes)
    yield from bps.open_run()
    yield from bps.mv(det.mode, "reference")
    yield from bps.trigger_and_read([det], name="reference")
    yield from bps.mv(det.mode, "sample")
    for i, pose in enumerate(poses):
        yield from bps.mv(*(x for pair in zip(axes, pose) for x in pair))
        yield from bps.trigger_and_read([det, *axes])
        # a checkpoint once the point is read: a pause from here on replays nothing already read (a checkpoint
        # before the move would make a resume rewind to it and read the point again)
        yield from bps.checkpoint()
        if i == pause_after:
            yield Msg("pause")
    yield from bps.close_run()


def test_the_motors_are_ophyd_asyncs_own_and_the_readings_are_the_table_where_they_stand(engine, devices):
    assert sim_motor_class().__name__ == "SimMotor"
    assert type(devices.axes.light_azimuth).__module__.endswith("_motor")
    docs = []
    engine(scan(devices, POSES), lambda name, doc: docs.append((name, doc)))
    table = builtin_table(MATERIAL).reshape(-1, 3)
    events = [doc for name, doc in docs if name == "event"][1:]
    assert len(events) == len(POSES)
    for event, pose in zip(events, POSES):
        data = event["data"]
        assert [data[n] for n in ("light_azimuth", "light_elevation", "sensor_azimuth", "sensor_elevation")] == \
            list(pose)
        rho = [data[f"detector-reflectance_{c}"] for c in "rgb"]
        assert rho == pytest.approx(table[cell_of_pose(Pose.from_degrees(pose))], rel=1e-9)


def test_the_detector_refuses_a_pose_the_rig_cannot_reach(engine, devices):
    det = devices.detector

    def plan():
        yield from bps.mv(devices.axes.sensor_azimuth, 170.0)  # beyond the sensor arm's -150..150
        yield from bps.trigger(det, wait=True)

    with pytest.raises(FailedStatus) as info:
        engine(plan())
    assert isinstance(info.value.__cause__, RigRejectedError) and info.value.__cause__.reason == "RANGE"

    def blocked():
        yield from bps.mv(*(x for pair in zip(devices.axes, (0.0, 30.0, 0.0, 30.0)) for x in pair))
        yield from bps.trigger(det, wait=True)

    with pytest.raises(FailedStatus, match="BLOCKED"):
        engine(blocked())


def test_a_pause_and_resume_mid_scan_gives_each_point_once(engine, devices):
    docs = []
    token = engine.subscribe(lambda name, doc: docs.append((name, doc)))
    try:
        with pytest.raises(RunEngineInterrupted):  # how a RunEngine says it paused
            engine(scan(devices, POSES, pause_after=2))
        assert engine.state == "paused"
        engine.resume()
    finally:
        engine.unsubscribe(token)
    assert engine.state == "idle"
    events = [doc for name, doc in docs if name == "event"][1:]
    elevations = [e["data"]["light_elevation"] for e in events]
    assert elevations == [p[1] for p in POSES], "a point was read twice or lost over the pause"
    assert [name for name, _ in docs].count("stop") == 1
