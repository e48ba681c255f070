"""A rig in process: ophyd-async's own simulated motors, and a detector fed by gonio's simulator optics.

Target (b) of issue 15 runs gonio's plans on hardware that is not gonio's:
the four axes are ``ophyd_async.sim.SimMotor`` instances (in degrees, instant
by default), and the detector (:class:`OpticsDetector`, the same interface
as the wire rig's :class:`~gonio.bluesky.rig_devices.GonioDetector`) reads
raw counts from :class:`gonio.sim.optics.Optics` for a material's table at
the pose the motors are at::

    from gonio.bluesky.sim_optics import sim_optics_rig

    devices = await sim_optics_rig("merl/dark-red-paint", noise=False)
    la, le, sa, se = devices.axes
    await asyncio.gather(la.set(0), le.set(30), sa.set(120), se.set(30))
    await devices.detector.trigger()

or from a rig TOML for ``gonio acquire --device ophyd:RIG.toml``
(:mod:`gonio.devices.ophyd_rig`)::

    [ophyd]
    factory = "gonio.bluesky.sim_optics:sim_optics_rig"
    [ophyd.args]
    material = "glossy-plastic"

**Reach.**  ``SimMotor`` has no travel limits and knows nothing of the other
arm, so the rig's reach (:meth:`gonio.devices.rig_model.RigModel.check_pose`:
each axis within its travel, the arms at least ``min_arm_angle`` apart) is
enforced where a real rig enforces it for the measurement: the detector
refuses to expose the sensor at a pose the rig could not drive to
(:class:`~gonio.bluesky.errors.RigRejectedError`, reason ``RANGE`` or
``BLOCKED``), and :class:`~gonio.devices.ophyd_rig.OphydRig` refuses the
move itself before any motor turns, as the rig's firmware answers ``RJ``.
No reading at an unreachable pose is ever produced.

``exposure_sleep`` (seconds of wall time per ms of exposure, default 0)
makes an exposure take time, as a sensor does; the crash tests use it to
catch a run in the middle.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from ..devices.ophyd_config import BlueskyMissing

try:
    import ophyd_async
except ImportError as error:  # the optional extra is not installed
    raise BlueskyMissing(error) from error

from ..devices.base import AXES, Pose, Reading
from ..devices.protocol import Flag
from ..reconstruction.materials import material_table
from ..sim.optics import Optics
from .detector import BrdfDetector, Lamp, now
from .errors import RigRejectedError
from .rig_devices import RigAxes, RigDevices, rig_model

__all__ = ["OpticsDetector", "sim_motor_class", "sim_optics_rig"]


def sim_motor_class():
    """``ophyd_async.sim.SimMotor`` (the ``bluesky`` extra installs ``ophyd-async[sim]``, which it needs)."""
    try:
        from ophyd_async.sim import SimMotor
    except ImportError as error:
        raise BlueskyMissing(error) from error
    return SimMotor


class OpticsDetector(BrdfDetector):
    """Counts from gonio's simulator optics at the motors' positions (module docstring).

    ``motors``: the four axes (:class:`~gonio.bluesky.rig_devices.RigAxes`),
    each with a ``user_readback`` (SimMotor) or ``readback`` signal in degrees.
    """

    def __init__(self, optics: Optics, motors: RigAxes, rig, *, exposure_sleep=0.0, name=""):
        self.optics = optics
        self.rig = rig
        self._motors = motors
        self.lamp_on = True
        self.exposure_sleep = float(exposure_sleep)
        super().__init__(self.pose, sensor=rig.sensor, name=name)

    async def pose(self) -> Pose:
        """Where the motors are (their readbacks, degrees, as a Pose)."""
        values = []
        for motor in self._motors:
            signal = getattr(motor, "user_readback", None)
            signal = motor.readback if signal is None else signal
            values.append(await signal.get_value())
        return Pose.from_degrees(values)

    async def switch_lamp(self, on: bool):
        self.lamp_on = bool(on)

    async def expose(self, exposure_ms, reference):
        pose = await self.pose()
        if not reference:
            reason = self.rig.check_pose(pose)
            if reason is not None:
                shown = ", ".join(f"{a} {v:g}" for a, v in zip(AXES, pose.degrees()))
                raise RigRejectedError(f"{self.name}: the rig {self.rig.name!r} cannot measure at {shown} "
                                       f"(degrees): {reason}", reason=reason)
        if self.exposure_sleep:
            await asyncio.sleep(exposure_ms * self.exposure_sleep)
        counts, saturated = self.optics.read(pose, exposure_ms, 1, self.lamp_on, 0.0, reference=reference)
        return Reading(tuple(counts), self.optics.dark, self.optics.full_well, float(exposure_ms), 1,
                       Flag.SATURATED if saturated else Flag.NONE, now())


async def sim_optics_rig(material="glossy-plastic", *, rig=None, noise=False, seed=0, instant=True,
                         exposure_sleep=0.0, name_prefix="") -> RigDevices:
    """ophyd-async SimMotors for the four axes and an :class:`OpticsDetector` for ``material``, connected.

    Parameters
    ----------
    material : str
        A built-in or shipped material (``merl/dark-red-paint``) or a MERL ``.binary`` file.
    rig : RigModel or path, optional
        The rig's geometry (reach, sensor); default the reference rig.
    noise : bool
        Shot and read noise on the counts (default off: exact readings).
    seed : int
        Seed of the noise.
    instant : bool
        SimMotors that arrive at once (default); False: they move at 1 degree/s (ophyd-async's default).
    exposure_sleep : float
        Wall seconds per ms of exposure (default 0: instant exposures).
    name_prefix : str
        Prefix of the device names.

    The motors start at the rig's home pose, the lamp on.  Await it in the
    event loop the devices will be used in.
    """
    model = rig_model(rig)
    if not (isinstance(exposure_sleep, (int, float)) and math.isfinite(exposure_sleep) and exposure_sleep >= 0):
        raise ValueError(f"exposure_sleep {exposure_sleep!r} is not a number of seconds per ms >= 0")
    table = material_table(material)
    optics = Optics(table, model, noise=bool(noise), rng=np.random.default_rng(int(seed)))
    sim_motor = sim_motor_class()
    motors = RigAxes(*(sim_motor(name=f"{name_prefix}{axis}", instant=bool(instant), initial_value=float(home),
                                units="deg") for axis, home in zip(AXES, model.home_pose_deg)))
    detector = OpticsDetector(optics, motors, model, exposure_sleep=exposure_sleep, name=f"{name_prefix}detector")
    lamp = Lamp(detector.switch_lamp, initial=True, name=f"{name_prefix}lamp")
    identity = {"model": "ophyd-async-sim-optics", "protocol": "ophyd-async",
                "firmware": getattr(ophyd_async, "__version__", "?"), "serial": f"SIM-OPTICS-{int(seed)}",
                "material": str(material)}
    devices = RigDevices(motors, detector, model, lamp, identity)
    await asyncio.gather(*(device.connect() for device in devices.devices()))
    return devices
