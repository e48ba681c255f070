"""The ophyd-async face of a protocol-v1 rig (the simulator or a serial rig), over the wire.

::

    from bluesky import RunEngine
    from bluesky.run_engine import call_in_bluesky_event_loop
    from gonio.bluesky.rig_devices import connect_rig

    RE = RunEngine(context_managers=[])
    devices = call_in_bluesky_event_loop(connect_rig("socket://127.0.0.1:7777"))
    la, le, sa, se = devices.axes          # GonioAxis: set(angle_deg) moves that axis, keeping the others
    det = devices.detector                 # GonioDetector: exposure_ms, mode, counts_r/g/b, ...
    RE(bp.count([det]))
    devices.close()

:func:`connect_rig` opens one protocol link (gonio's
:class:`~gonio.devices.serial_rig.SerialRig`, so the same framing, retries
and reconnections as ``gonio acquire``), identifies the rig, homes it and
lights the lamp (both optional), and returns a :class:`RigDevices` whose
devices share that link:

- :class:`GonioAxis` (``StandardReadable`` + ``StandardMovable``, one per
  axis of :data:`gonio.devices.base.AXES`, in degrees): ``set(angle)`` moves
  that axis with the other three held at their last targets, and completes
  once the rig reports the move settled (``STATUS`` IDLE).  Sets of several
  axes issued together (``bps.mv(la, 0, le, 30, sa, 180, se, 30)``, which
  sets all four before waiting) are sent as **one** ``MOVE``, as the rig
  moves its axes together.  The readback is the position the rig settled at;
  ``low_limit``/``high_limit`` (configuration) are the axis' travel from the
  rig's geometry; a target outside them is refused before anything is sent,
  and a pose the rig refuses as blocked (the arms too close) fails the set.
- :class:`GonioDetector` (:class:`~gonio.bluesky.detector.BrdfDetector`):
  ``trigger()`` sends ``MEAS`` (mode ``"sample"``) or ``REF`` (mode
  ``"reference"``) at ``exposure_ms``.
- :class:`GonioLamp`: ``set(True)``/``set(False)`` lights or puts out the lamp.

Every exchange runs in the link's one I/O thread (the serial driver blocks;
the event loop never does), under a lock, so the link is shared safely by
the devices and by other threads (:meth:`RigLink.sync`).  The driver is not
re-entrant: a ``stop()`` during a move sends ``STOP`` once the move in
progress has ended, as gonio's own engine does.  A device error surfaces as
the exception ophyd-async users expect (:mod:`gonio.bluesky.errors`:
``TimeoutError``, ``ValueError``, ``RuntimeError`` kinds), with gonio's
:class:`~gonio.devices.base.DeviceError` as its cause.
"""

from __future__ import annotations

import asyncio
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path

from ..devices.ophyd_config import BlueskyMissing

try:
    from ophyd_async.core import (
        MovableLogic,
        StandardMovable,
        StandardReadable,
        soft_signal_r_and_setter,
        soft_signal_rw,
    )
    from ophyd_async.core import StandardReadableFormat as Format
except ImportError as error:  # the optional extra is not installed
    raise BlueskyMissing(error) from error

from ..devices.base import AXES, DeviceError, Pose
from ..devices.rig_model import RigModel
from ..devices.serial_rig import SerialRig
from ..devices.urls import check_device_url
from .detector import BrdfDetector, Lamp
from .errors import RigRejectedError, surface

__all__ = ["GonioAxis", "GonioDetector", "GonioLamp", "RigAxes", "RigDevices", "RigLink", "connect_rig",
           "rig_model"]

#: Event-loop turns a move waits for the other axes' sets before it sends one MOVE for all of them.
COALESCE_TICKS = 3


def rig_model(rig=None) -> RigModel:
    """A :class:`RigModel` from ``rig``: None (the reference rig), a RigModel, or a rig TOML path."""
    if rig is None:
        return RigModel.default()
    if isinstance(rig, RigModel):
        return rig
    if isinstance(rig, (str, Path)):
        return RigModel.load(rig)
    raise TypeError(f"rig must be a RigModel, a rig TOML path or None, got {type(rig).__name__}")


class _Batch:
    """Axis targets set together, sent as one MOVE; ``done`` resolves when the rig has settled."""

    def __init__(self, loop):
        self.targets: dict[int, float] = {}
        self.done = loop.create_future()
        self.task = None


class RigLink:
    """One protocol link shared by a rig's devices: an I/O thread, a lock, the pose last commanded.

    ``driver`` is a :class:`~gonio.devices.serial_rig.SerialRig` (or any
    gonio Device); ``rig`` its geometry.  :meth:`call` runs a driver method
    in the I/O thread from the event loop, :meth:`sync` from any thread.
    """

    def __init__(self, driver, rig: RigModel):
        self.driver = driver
        self.rig = rig
        self._lock = threading.Lock()
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="gonio-rig-io")
        #: Degrees of the last settled target (None: unknown, ask the rig).
        self.commanded: list[float] | None = None
        self._readbacks: dict[int, object] = {}
        self._batch: _Batch | None = None
        self._moving: asyncio.Lock | None = None
        self.closed = False

    def sync(self, method, *args):
        """``method(*args)`` under the link's lock (any thread; gonio's DeviceError as raised)."""
        with self._lock:
            return method(*args)

    async def call(self, method, *args):
        """``method(*args)`` in the I/O thread; a DeviceError surfaces as :mod:`gonio.bluesky.errors` says."""
        if self.closed:
            raise RuntimeError(f"the link to {self.driver!r} is closed")
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(self._executor, self.sync, method, *args)
        except DeviceError as error:
            raise surface(error) from error

    def add_readback(self, index, setter):
        self._readbacks[index] = setter

    def _publish(self, degrees):
        for index, setter in self._readbacks.items():
            setter(float(degrees[index]))

    async def position_deg(self) -> list[float]:
        """The axes' present positions (``POS``), degrees, published to the readbacks.

        Rounded to 1e-9 degree: the wire carries 12 significant digits, and
        the round trip through the driver's radians should not show as
        29.999999999999996.
        """
        degrees = [round(d, 9) for d in (await self.call(self.driver.position)).degrees()]
        self._publish(degrees)
        return degrees

    async def pose(self) -> Pose | None:
        """Where the arms are: the last settled target, else asked (``POS``)."""
        if self.commanded is None:
            self.commanded = await self.position_deg()
        return Pose.from_degrees(self.commanded)

    async def move_axis(self, index: int, angle_deg: float):
        """Move axis ``index`` to ``angle_deg`` (the others held); returns once the rig has settled.

        Sets of other axes made in the same few loop turns join the same MOVE.
        """
        loop = asyncio.get_running_loop()
        batch = self._batch
        if batch is None:
            batch = self._batch = _Batch(loop)
            batch.task = loop.create_task(self._send(batch))
        batch.targets[index] = float(angle_deg)
        await asyncio.shield(batch.done)

    async def _send(self, batch: _Batch):
        for _ in range(COALESCE_TICKS):
            await asyncio.sleep(0)
        if self._moving is None:
            self._moving = asyncio.Lock()
        async with self._moving:
            if self._batch is batch:
                self._batch = None  # later sets start the next MOVE
            try:
                target = list(self.commanded) if self.commanded is not None else await self.position_deg()
                for index, value in batch.targets.items():
                    target[index] = value
                pose = Pose.from_degrees(target)
                reason = self.rig.check_pose(pose)
                if reason is not None:
                    shown = ", ".join(f"{a} {v:g}" for a, v in zip(AXES, target))
                    raise RigRejectedError(f"{self.rig.name} cannot drive to {shown} (degrees): {reason} "
                                           "(RANGE: an axis outside its travel; BLOCKED: the arms closer than "
                                           f"{math.degrees(self.rig.min_arm_angle):g} degrees)", reason=reason)
                self.commanded = None  # unknown until the move has settled
                await self.call(self.driver.move_to, pose)
                self.commanded = target
                self._publish(target)
            except BaseException as error:  # every waiting set fails with it
                if not batch.done.done():
                    batch.done.set_exception(error)
                    batch.done.exception()  # retrieved: a set stopped meanwhile does not warn
                if not isinstance(error, Exception):
                    raise
            else:
                batch.done.set_result(None)

    async def stop(self):
        """``STOP`` (after the move in progress, if any); the position is asked again before the next move."""
        await self.call(self.driver.stop)
        self.commanded = None

    async def home(self):
        """``HOME`` and wait until homed; the readbacks show the home position."""
        await self.call(self.driver.home)
        self.commanded = await self.position_deg()

    async def set_lamp(self, on: bool):
        await self.call(self.driver.set_lamp, bool(on))

    def close(self):
        """Close the driver's port and end the I/O thread (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            self.sync(self.driver.close)
        finally:
            self._executor.shutdown(wait=False)


@dataclass
class _AxisLogic(MovableLogic[float]):
    """How a :class:`GonioAxis` moves: through its rig's shared link."""

    link: RigLink = None
    index: int = 0

    async def check_move(self, new_position: float) -> None:
        axis = self.link.rig.axes[self.index]
        low, high = math.degrees(axis.minimum), math.degrees(axis.maximum)
        value = float(new_position)
        if not (math.isfinite(value) and low <= value <= high):
            raise RigRejectedError(f"{axis.name} {value:g} degrees is outside the axis' travel "
                                   f"{low:g}..{high:g} (RANGE)", reason="RANGE")

    async def move(self, new_position: float, timeout) -> None:
        await self.setpoint.set(float(new_position))
        await self.link.move_axis(self.index, new_position)

    async def ensure_stopped(self) -> None:
        await self.link.stop()


class GonioAxis(StandardReadable, StandardMovable[float]):
    """One axis of a protocol-v1 rig, in degrees (module docstring); ``axis_name`` one of ``AXES``."""

    def __init__(self, link: RigLink, axis_name: str, name: str = ""):
        if axis_name not in AXES:
            raise ValueError(f"axis {axis_name!r} is not one of {', '.join(AXES)}")
        self._link = link
        self._index = AXES.index(axis_name)
        axis = link.rig.axes[self._index]
        start = float(link.commanded[self._index]) if link.commanded is not None else 0.0
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.readback, set_readback = soft_signal_r_and_setter(float, start, units="deg", precision=6)
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.low_limit, _ = soft_signal_r_and_setter(float, math.degrees(axis.minimum), units="deg")
            self.high_limit, _ = soft_signal_r_and_setter(float, math.degrees(axis.maximum), units="deg")
        self.setpoint = soft_signal_rw(float, start, units="deg", precision=6)
        link.add_readback(self._index, set_readback)
        super().__init__(name=name)

    @cached_property
    def logic(self) -> _AxisLogic:
        return _AxisLogic(setpoint=self.setpoint, readback=self.readback, link=self._link, index=self._index)


class GonioDetector(BrdfDetector):
    """The rig's sensor (``MEAS``) and lamp monitor (``REF``) over the shared link."""

    def __init__(self, link: RigLink, name: str = ""):
        self._link = link
        super().__init__(link.pose, sensor=link.rig.sensor, name=name)

    async def expose(self, exposure_ms, reference):
        method = self._link.driver.reference if reference else self._link.driver.measure
        return await self._link.call(method, exposure_ms)


class GonioLamp(Lamp):
    """The rig's lamp (``SET LAMP ON``/``OFF``) over the shared link."""

    def __init__(self, link: RigLink, initial: bool = False, name: str = ""):
        super().__init__(link.set_lamp, initial, name=name)


@dataclass
class RigAxes:
    """The four axes by name; iterates (and unpacks) in the order of :data:`gonio.devices.base.AXES`."""

    light_azimuth: object
    light_elevation: object
    sensor_azimuth: object
    sensor_elevation: object

    def __iter__(self):
        return iter(getattr(self, f.name) for f in fields(self))

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class RigDevices:
    """A rig's ophyd-async devices: ``axes``, ``detector``, ``lamp`` (or None), with the rig's geometry.

    ``link`` is the shared protocol link of a wire rig (:func:`connect_rig`),
    None for an in-process one (:mod:`gonio.bluesky.sim_optics`).
    """

    axes: RigAxes
    detector: BrdfDetector
    rig: RigModel
    lamp: Lamp | None = None
    identity: dict = field(default_factory=dict)
    link: RigLink | None = None

    def devices(self):
        """Every device, for ``connect()`` and for a plan's list of detectors and motors."""
        return [*self.axes, self.detector, *([self.lamp] if self.lamp is not None else [])]

    async def home(self):
        """Home the rig (``HOME`` on a wire rig; a move of the axes to the rig's home pose otherwise)."""
        if self.link is not None:
            await self.link.home()
            return
        await asyncio.gather(*(axis.set(angle) for axis, angle in zip(self.axes, self.rig.home_pose_deg)))

    def close(self):
        """Close the link (a no-op for an in-process rig); the devices cannot be used afterwards."""
        if self.link is not None:
            self.link.close()


async def connect_rig(url, *, rig=None, home=True, lamp=True, name_prefix="", poll_interval=0.0,
                      reply_timeout=0.5, transcript=None) -> RigDevices:
    """Connect to the protocol-v1 rig at ``url`` and return its ophyd-async devices (module docstring).

    Parameters
    ----------
    url : str
        ``socket://HOST:PORT`` (the simulator, ``gonio.sim.launch.simulator``),
        ``rfc2217://``, a serial device path, or ``loop://`` in tests
        (:func:`gonio.devices.urls.check_device_url`).
    rig : RigModel or path, optional
        The rig's geometry (limits, reach, timeouts, sensor); default the reference rig.
    home, lamp : bool
        Home the rig and light the lamp before returning (default both).
    name_prefix : str
        Prefix of the device names (``light_azimuth``, ..., ``detector``, ``lamp``).
    poll_interval, reply_timeout, transcript
        :class:`~gonio.devices.serial_rig.SerialRig` options (0.01 s polling on hardware).

    Must be awaited in the event loop the devices will be used in (Bluesky's:
    ``call_in_bluesky_event_loop(connect_rig(url))``).  A URL that is not a
    rig's port is a :class:`~gonio.devices.urls.DeviceUrlError`; a rig that
    does not answer or refuses fails as :mod:`gonio.bluesky.errors` says.
    """
    check_device_url(url, allow_test_schemes=True)
    model = rig_model(rig)
    driver = SerialRig(url, rig=model, poll_interval=poll_interval, reply_timeout=reply_timeout,
                       transcript=transcript)
    link = RigLink(driver, model)
    try:
        await link.call(driver.connect)
        identity = await link.call(driver.identify)
        if home:
            await link.call(driver.home)
        if lamp:
            await link.set_lamp(True)
        link.commanded = await link.position_deg()
        axes = RigAxes(*(GonioAxis(link, axis, name=f"{name_prefix}{axis}") for axis in AXES))
        devices = RigDevices(axes, GonioDetector(link, name=f"{name_prefix}detector"), model,
                             GonioLamp(link, initial=lamp, name=f"{name_prefix}lamp"), identity, link)
        await asyncio.gather(*(device.connect() for device in devices.devices()))
    except BaseException:
        link.close()
        raise
    return devices
