"""The ophyd-async face of a protocol-v1 rig (the simulator or a serial rig), over the wire.

::

    from bluesky import RunEngine
    from bluesky import plans as bp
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

- :class:`GonioAxis` (``StandardReadable`` + bluesky ``Movable``, one per
  axis of :data:`gonio.devices.base.AXES`, in degrees): ``set(angle)`` moves
  that axis with the other three held at their last targets, and completes
  once the rig reports the move settled (``STATUS`` IDLE).  Sets of several
  axes issued together (``bps.mv(la, 0, le, 30, sa, 120, se, 30)``, which
  sets all four before waiting) are sent as **one** ``MOVE``, as the rig
  moves its axes together.  The readback is the position the rig settled at;
  ``low_limit``/``high_limit`` (configuration) are the axis' travel from the
  rig's geometry; a target outside them is refused before anything is sent,
  and a pose the rig refuses as blocked (the arms too close) fails the set.
- :class:`GonioDetector` (:class:`~gonio.bluesky.detector.BrdfDetector`):
  ``trigger()`` sends ``MEAS`` (mode ``"sample"``) or ``REF`` (mode
  ``"reference"``) at ``exposure_ms``.
- :class:`GonioLamp`: ``set(True)``/``set(False)`` lights or puts out the lamp.

Every exchange runs under the link's lock, so the link is shared safely by
the devices and by other threads (:meth:`RigLink.sync`): on hardware in the
link's one I/O thread (the serial driver blocks; the event loop does not),
on a rig at a loopback socket (gonio's simulator) in the event loop itself,
where a hand-over to a thread would cost more than the exchange (``io``).  A
``MOVE`` returns at once and the settling is polled with ``STATUS`` from the
loop, so a ``stop()`` during a move sends ``STOP`` between two polls and
ends the move where the axes stopped.  A device error surfaces as
the exception ophyd-async users expect (:mod:`gonio.bluesky.errors`:
``TimeoutError``, ``ValueError``, ``RuntimeError`` kinds), with gonio's
:class:`~gonio.devices.base.DeviceError` as its cause.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from pathlib import Path

from ..devices.ophyd_config import BlueskyMissing

try:
    from bluesky.protocols import Checkable, Locatable, Location, Stoppable
    from ophyd_async.core import AsyncStatus, StandardReadable, StoppedError, soft_signal_r_and_setter
    from ophyd_async.core import StandardReadableFormat as Format
except ImportError as error:  # the optional extra is not installed
    raise BlueskyMissing(error) from error

from ..devices.base import AXES, DeviceError, DeviceTimeout, Pose
from ..devices.rig_model import RigModel
from ..devices.serial_rig import POLL_INTERVAL_S, SerialRig
from ..devices.urls import check_device_url, is_on_this_machine
from .detector import BrdfDetector, Lamp
from .errors import RigRejectedError, surface
from .flyer import RigFlyer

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


def shown_pose(degrees, names=False):
    """A pose in degrees for messages: ``0 30 120 30``, or with ``names`` ``light_azimuth 0, ...``."""
    if names:
        return ", ".join(f"{a} {v:g}" for a, v in zip(AXES, degrees))
    return " ".join(f"{v:g}" for v in degrees)


class _Batch:
    """Axis targets set together, sent as one MOVE; ``done`` resolves when the rig has settled."""

    def __init__(self, loop):
        self.targets: dict[int, float] = {}
        self.done = loop.create_future()
        self.task = None


#: How a link runs its exchanges: in its I/O thread, or in the event loop itself.
IO_MODES = ("thread", "inline")


class RigLink:
    """One protocol link shared by a rig's devices: an I/O thread, a lock, the pose last commanded.

    ``driver`` is a :class:`~gonio.devices.serial_rig.SerialRig` (or any
    gonio Device); ``rig`` its geometry.  :meth:`call` runs a driver method
    from the event loop, :meth:`sync` from any thread.  ``io``: ``"thread"``
    runs each exchange in the link's I/O thread, so the loop goes on while a
    move settles or an exposure integrates (a rig's moves take seconds);
    ``"inline"`` runs it in the loop's own thread, which then waits for it:
    on the simulator at ``--speed 0``, where every exchange is a fraction of
    a millisecond, the hand-over to a thread and back costs more than the
    exchange (several times more on a loaded machine).
    """

    def __init__(self, driver, rig: RigModel, io="thread"):
        if io not in IO_MODES:
            raise ValueError(f"io {io!r} is not one of {', '.join(IO_MODES)}")
        self.driver = driver
        self.rig = rig
        self.io = io
        self._lock = threading.Lock()
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="gonio-rig-io") if io == "thread" else None
        #: Degrees of the last settled target (None: unknown, ask the rig).
        self.commanded: list[float] | None = None
        self._readbacks: dict[int, object] = {}
        self._batch: _Batch | None = None
        self._moving: asyncio.Lock | None = None
        self._stops = 0  # STOPs sent: a move sees one arrive while it waits
        self._stop_success = False
        self.closed = False

    def sync(self, method, *args):
        """``method(*args)`` under the link's lock (any thread; gonio's DeviceError as raised)."""
        with self._lock:
            return method(*args)

    async def call(self, method, *args):
        """``method(*args)`` as ``io`` says; a DeviceError surfaces as :mod:`gonio.bluesky.errors` says."""
        if self.closed:
            raise RuntimeError(f"the link to {self.driver!r} is closed")
        try:
            if self._executor is None:
                return self.sync(method, *args)
            return await asyncio.get_running_loop().run_in_executor(self._executor, self.sync, method, *args)
        except DeviceError as error:
            raise surface(error) from error

    def add_readback(self, index, setter):
        self._readbacks[index] = setter

    def publish(self, degrees):
        """Show ``degrees`` (four angles) in the axes' readbacks (call from the event loop)."""
        for index, setter in self._readbacks.items():
            setter(float(degrees[index]))

    async def position_deg(self) -> list[float]:
        """The axes' present positions (``POS``), degrees, published to the readbacks.

        Rounded to 1e-9 degree: the wire carries 12 significant digits, and
        the round trip through the driver's radians should not show as
        29.999999999999996.
        """
        degrees = [round(d, 9) for d in (await self.call(self.driver.position)).degrees()]
        self.publish(degrees)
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
                start = list(self.commanded) if self.commanded is not None else await self.position_deg()
                target = list(start)
                for index, value in batch.targets.items():
                    target[index] = value
                pose = Pose.from_degrees(target)
                reason = self.rig.check_pose(pose)
                if reason is not None:
                    raise RigRejectedError(f"{self.rig.name} cannot drive to {shown_pose(target, True)} (degrees): "
                                           f"{reason} "
                                           "(RANGE: an axis outside its travel; BLOCKED: the arms closer than "
                                           f"{math.degrees(self.rig.min_arm_angle):g} degrees)", reason=reason)
                self.commanded = None  # unknown until the move has settled
                if await self._move(pose, Pose.from_degrees(start), shown_pose(target)):
                    self.commanded = target
                    self.publish(target)
                else:  # stopped short, and told to count that as done: the readbacks show where
                    await self.position_deg()
            except BaseException as error:  # every waiting set fails with it
                if not batch.done.done():
                    batch.done.set_exception(error)
                    batch.done.exception()  # retrieved: a set stopped meanwhile does not warn
                if not isinstance(error, Exception):
                    raise
            else:
                batch.done.set_result(None)

    async def _move(self, pose, previous, shown) -> bool:
        """Drive to ``pose``: ``MOVE``, then ``STATUS`` polls with the loop free in between; True once settled.

        Between polls a :meth:`stop` can go out, which ends the move: False
        after ``stop(success=True)``, else ophyd-async's ``StoppedError``.  A
        fault flag is the driver's DeviceFault; no IDLE within the rig model's
        time-out (twice the predicted move plus a second) sends ``STOP`` and is
        a DeviceTimeout, as :meth:`SerialRig.move_to
        <gonio.devices.serial_rig.SerialRig.move_to>` does.  A driver without
        ``start_move`` (another gonio Device) makes its blocking ``move_to``.
        """
        driver = self.driver
        if not hasattr(driver, "start_move"):
            await self.call(driver.move_to, pose)
            return True
        doing = f"moving to {shown} (degrees)"
        stops = self._stops
        timeout = self.rig.move_timeout(previous, pose)
        deadline = time.monotonic() + timeout
        status = await self.call(driver.start_move, pose)
        first = True
        while True:
            if status.faults:
                error = driver.fault_error(status.flags, doing)
                raise surface(error) from error
            if self._stops != stops:
                if self._stop_success:
                    return False
                raise StoppedError(f"{self.rig.name}: {doing} was stopped")
            if not first and not status.busy:
                driver.settled(pose)
                return True
            if time.monotonic() > deadline:
                await self.call(driver.stop)
                error = DeviceTimeout(f"{driver.url}: {doing} did not end in time ({timeout:.3g} s); the axes were "
                                      "stopped", driver.transcript_lines())
                raise surface(error) from error
            await asyncio.sleep(0.0 if first else getattr(driver, "poll_interval", 0.0))  # the first poll at once
            status = await self.call(driver.status)
            first = False

    async def stop(self, success: bool = False):
        """``STOP`` now (a move in progress ends: ``StoppedError``, or done with ``success``); the position
        is asked again before the next move."""
        self._stops += 1
        self._stop_success = bool(success)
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
            if self._executor is not None:
                self._executor.shutdown(wait=False)


class GonioAxis(StandardReadable, Locatable[float], Stoppable, Checkable[float]):
    """One axis of a protocol-v1 rig, in degrees (module docstring); ``axis_name`` one of ``AXES``.

    A bluesky ``Movable`` (``Locatable``, ``Stoppable``, ``Checkable``):
    ``set()`` returns an ophyd-async ``AsyncStatus`` that completes once the
    rig has settled.  It is not built on ophyd-async's ``StandardMovable``,
    whose per-move watcher (a subscription to the readback, a ``describe()``,
    progress updates) costs several times the rig's own exchange on the
    simulator: the rig reports no intermediate positions to watch, only BUSY
    until settled.
    """

    def __init__(self, link: RigLink, axis_name: str, name: str = ""):
        if axis_name not in AXES:
            raise ValueError(f"axis {axis_name!r} is not one of {', '.join(AXES)}")
        self._link = link
        self._index = AXES.index(axis_name)
        axis = link.rig.axes[self._index]
        self._low, self._high = math.degrees(axis.minimum), math.degrees(axis.maximum)
        start = float(link.commanded[self._index]) if link.commanded is not None else 0.0
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.readback, set_readback = soft_signal_r_and_setter(float, start, units="deg", precision=6)
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.low_limit, _ = soft_signal_r_and_setter(float, self._low, units="deg")
            self.high_limit, _ = soft_signal_r_and_setter(float, self._high, units="deg")
        self.setpoint, self._set_setpoint = soft_signal_r_and_setter(float, start, units="deg", precision=6)
        link.add_readback(self._index, set_readback)
        super().__init__(name=name)

    def set_name(self, name: str, *, child_name_separator: str | None = None) -> None:
        super().set_name(name, child_name_separator=child_name_separator)
        self.readback.set_name(name)  # in read() and in documents the axis' value is under its own name

    def _check(self, value):
        try:
            angle = float(value)
        except (TypeError, ValueError):
            raise RigRejectedError(f"{self.name}: {value!r} is not an angle in degrees", reason="BADARG") from None
        if not (math.isfinite(angle) and self._low <= angle <= self._high):
            raise RigRejectedError(f"{self.name} {angle:g} degrees is outside the axis' travel "
                                   f"{self._low:g}..{self._high:g} (RANGE)", reason="RANGE")
        return angle

    async def check_value(self, value: float) -> None:
        """Raise RigRejectedError (a ValueError) for a target outside the axis' travel."""
        self._check(value)

    def set(self, value: float, timeout=None) -> AsyncStatus:
        """Move to ``value`` degrees (the other axes held); done once the rig has settled."""
        return AsyncStatus(self._move(value), name=self.name)

    async def _move(self, value):
        angle = self._check(value)
        self._set_setpoint(angle)
        await self._link.move_axis(self._index, angle)

    async def stop(self, *, success: bool = False) -> None:
        """``STOP`` the rig now: a move in progress ends where the axes stop (``StoppedError``, or done with
        ``success``)."""
        await self._link.stop(success)

    async def locate(self) -> Location[float]:
        setpoint, readback = await asyncio.gather(self.setpoint.get_value(), self.readback.get_value())
        return Location(setpoint=setpoint, readback=readback)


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
    #: The rig as one Bluesky flyer (:class:`~gonio.bluesky.flyer.RigFlyer`, for ``brdf_fly``), wire rigs only.
    flyer: object | None = None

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


async def connect_rig(url, *, rig=None, home=True, lamp=True, name_prefix="", poll_interval=POLL_INTERVAL_S,
                      reply_timeout=0.5, transcript=None, io="auto") -> RigDevices:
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
        :class:`~gonio.devices.serial_rig.SerialRig` options; the default polls
        a move's ``STATUS`` at once, then every 10 ms while the rig is busy
        (the protocol's minimum on hardware; the simulator at ``--speed 0`` is
        idle by the first poll, so it never waits).
    io : str
        Where the exchanges run (:class:`RigLink`): ``"thread"``, ``"inline"``,
        or ``"auto"`` (default): inline where the exchanges return at once,
        on ``loop://`` and a ``socket://`` on this machine (the simulator),
        else in the I/O thread: on a serial line or a rig on the network, an
        exposure must not hold up the event loop
        (:func:`~gonio.devices.urls.is_on_this_machine`).

    Must be awaited in the event loop the devices will be used in (Bluesky's:
    ``call_in_bluesky_event_loop(connect_rig(url))``).  A URL that is not a
    rig's port is a :class:`~gonio.devices.urls.DeviceUrlError`; a rig that
    does not answer or refuses fails as :mod:`gonio.bluesky.errors` says.
    """
    check_device_url(url, allow_test_schemes=True)
    model = rig_model(rig)
    driver = SerialRig(url, rig=model, poll_interval=poll_interval, reply_timeout=reply_timeout,
                       transcript=transcript)
    if io == "auto":
        io = "inline" if is_on_this_machine(url) else "thread"
    link = RigLink(driver, model, io=io)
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
                             GonioLamp(link, initial=lamp, name=f"{name_prefix}lamp"), identity, link,
                             RigFlyer(link, name=f"{name_prefix}flyer"))
        await asyncio.gather(*(device.connect() for device in devices.devices()))
    except BaseException:
        link.close()
        raise
    return devices
