"""``OphydRig``: a gonio :class:`~gonio.devices.base.Device` on ophyd-async devices (issue 15).

gonio's own engine (:class:`gonio.acquisition.engine.RunEngine`), its store,
pause/resume/abort and crash resume then work unchanged on any rig that
Bluesky can drive: four ophyd-async ``Movable`` axes (in degrees) and a
detector with the interface of :class:`gonio.bluesky.detector.BrdfDetector`
(``exposure_ms``, ``mode`` ``"sample"``/``"reference"``, ``trigger()``, and
``counts_r/g/b``, ``dark``, ``full_well``, ``gain``, ``saturated`` in its
reading), optionally a lamp (``set(True)``/``set(False)``).  The OphydRig
runs its own asyncio loop in a thread and creates and drives the devices
there, so the engine's run thread calls it as it calls a SerialRig.

It is configured from the rig's TOML file (``gonio/devices/default_rig.toml``
documents the geometry) with one more table, which the geometry ignores::

    [ophyd]
    # "package.module:function" returning (or an async function resolving to)
    # gonio.bluesky.rig_devices.RigDevices, or any object holding the devices
    factory = "gonio.bluesky.sim_optics:sim_optics_rig"
    timeout = 60                     # seconds for one exposure or move (optional)
    [ophyd.args]                     # keyword arguments of the factory (optional);
    material = "glossy-plastic"      # a factory with a `rig` parameter gets this file's rig
    [ophyd.axes]                     # which device is which axis (optional; these are RigDevices')
    light_azimuth = "axes.light_azimuth"
    light_elevation = "axes.light_elevation"
    sensor_azimuth = "axes.sensor_azimuth"
    sensor_elevation = "axes.sensor_elevation"
    # detector = "detector"; lamp = "lamp" (or false: no lamp), attribute paths too (optional)

and used from the command line or the library, never from the HTTP API
(which accepts only port URLs, :mod:`gonio.devices.urls`; an import path in a
request would run code)::

    gonio acquire --device ophyd:RIG.toml --plan plan.json --db runs.sqlite

    from gonio.devices.ophyd_rig import OphydRig, device_factory
    engine = RunEngine(store, device_factory=device_factory())  # "ophyd:PATH" runs get an OphydRig

A run records its device as ``ophyd:`` and the file's absolute path
(:func:`ophyd_device`), so ``gonio acquire --run ID`` goes on with it from
any folder.  ``OphydRig`` moves only to poses the rig's geometry allows
(:meth:`~gonio.devices.rig_model.RigModel.check_pose`), refusing others
with the :class:`~gonio.devices.base.DeviceRejected` a rig's ``RJ RANGE`` /
``RJ BLOCKED`` gives; an ophyd-async error becomes gonio's
:class:`~gonio.devices.base.DeviceError` (the one behind it, when a gonio
rig raised it: :mod:`gonio.bluesky.errors`), so a run fails with the same
events as on a serial fault.

This module needs bluesky and ophyd-async only once an OphydRig connects;
importing it does not (``import gonio`` must work without the extra).
The configuration and the check for the extra are :mod:`gonio.devices.ophyd_config`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import inspect
import math
import threading

from ..errors import GonioError
from .base import AXES, Device, DeviceError, DeviceRejected, DeviceTimeout, Pose, Reading, Status
from .ophyd_config import (
    DEFAULT_AXES,
    DEFAULT_TIMEOUT_S,
    EXTRA,
    SCHEME,
    BlueskyMissing,
    OphydConfig,
    is_ophyd_device,
    load_ophyd_config,
    ophyd_device,
    require_bluesky,
    resolve_factory,
)
from .protocol import Flag
from .rig_file import RigConfigError


def device_factory(rig=None):
    """A RunEngine ``device_factory``: an OphydRig for ``ophyd:PATH``, else a SerialRig on the URL.

    For the command line and the library only: never give a factory that
    accepts ``ophyd:`` to a service whose devices come from requests.
    """
    def factory(device):
        if is_ophyd_device(device):
            return OphydRig.from_file(device[len(SCHEME):])
        from .rig_model import RigModel
        from .serial_rig import SerialRig

        return SerialRig(device, rig=rig if rig is not None else RigModel.default())

    return factory


# ---------------------------------------------------------------------------
# The device


def _attribute(obj, path, source, key):
    for part in path.split("."):
        if isinstance(obj, dict) and part in obj:
            obj = obj[part]
            continue
        if not hasattr(obj, part):
            raise RigConfigError(source, key, f"what the factory returned has no {path!r} (no {part!r})")
        obj = getattr(obj, part)
    return obj


def _device_error(error, doing):
    """gonio's DeviceError for an exception of the ophyd side (the one behind it when a gonio rig raised it)."""
    seen = set()
    cause = error
    while cause is not None and id(cause) not in seen:  # FailedStatus -> RigError -> DeviceError
        seen.add(id(cause))
        if isinstance(cause, DeviceError):
            return cause
        inner = getattr(cause, "device_error", None)
        if isinstance(inner, DeviceError):
            return inner
        cause = cause.__cause__
    message = f"ophyd rig: {doing} failed: {type(error).__name__}: {error}"
    reason = getattr(error, "reason", None)
    if reason in ("RANGE", "BLOCKED"):
        return DeviceRejected(message, reason)
    if isinstance(error, TimeoutError):
        return DeviceTimeout(message)
    return DeviceError(message)


async def _awaited(method, *args):
    """``await method(*args)`` inside the rig's loop (an ophyd-async status is made in a running loop)."""
    return await method(*args)


class OphydRig(Device):
    """A gonio Device on ophyd-async devices (module docstring).

    Parameters
    ----------
    factory : callable or str
        Returns (or resolves to) the object holding the devices; a
        ``"package.module:function"`` string is imported at :meth:`connect`.
    rig : RigModel
        The rig's geometry: its reach, home pose and move time-outs.
    args : dict
        Keyword arguments of the factory (it gets ``rig`` too when it takes one and ``args`` has none).
    axes, detector, lamp, timeout
        As the ``[ophyd]`` table's keys (attribute paths; ``lamp`` None: no lamp).
    """

    def __init__(self, factory, rig, *, args=None, axes=None, detector="detector", lamp="lamp",
                 timeout=DEFAULT_TIMEOUT_S, source="<OphydRig>"):
        self.factory = factory
        self.rig = rig
        self.args = dict(args or {})
        self.axis_paths = dict(axes or DEFAULT_AXES)
        self.detector_path = detector
        self.lamp_path = lamp
        self.timeout = float(timeout)
        self.source = source
        self.devices = None
        self.axes = ()
        self.detector = None
        self.lamp = None
        self._loop = None
        self._thread = None
        self._lamp_on = False
        self._last = None  # Pose last reached (None: unknown)
        self._exposure = None
        self._mode = None

    @classmethod
    def from_file(cls, path):
        """An OphydRig configured by the rig file at ``path`` (checked now, imported at :meth:`connect`)."""
        config = load_ophyd_config(path)
        return cls(config.factory, config.rig, args=config.args, axes=config.axes, detector=config.detector,
                   lamp=config.lamp, timeout=config.timeout, source=config.source)

    # ------------------------------------------------------------------ the loop thread

    def _run(self, coro, timeout, doing):
        """Run ``coro`` in the rig's loop; gonio's DeviceError for whatever goes wrong (DeviceTimeout in time)."""
        if self._loop is None:
            coro.close()
            raise DeviceError(f"ophyd rig {self.source}: not connected (call connect() first)")
        future = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return future.result(timeout)
        except concurrent.futures.TimeoutError:
            future.cancel()
            raise DeviceTimeout(f"ophyd rig {self.source}: {doing} did not end within {timeout:g} s") from None
        except GonioError as error:
            if isinstance(error, DeviceError):
                raise
            raise _device_error(error, doing) from error
        except Exception as error:
            raise _device_error(error, doing) from error

    async def _build(self):
        factory = self.factory
        if isinstance(factory, str):
            factory = resolve_factory(factory, self.source)
        args = dict(self.args)
        try:
            takes_rig = "rig" in inspect.signature(factory).parameters
        except (TypeError, ValueError):
            takes_rig = False
        if takes_rig and "rig" not in args:
            args["rig"] = self.rig
        devices = factory(**args)
        if inspect.isawaitable(devices):
            devices = await devices
        axes = tuple(_attribute(devices, self.axis_paths[axis], self.source, f"ophyd.axes.{axis}") for axis in AXES)
        detector = _attribute(devices, self.detector_path, self.source, "ophyd.detector")
        lamp = None if self.lamp_path is None else _attribute(devices, self.lamp_path, self.source, "ophyd.lamp")
        for device in (*axes, detector, *([lamp] if lamp is not None else [])):
            connect = getattr(device, "connect", None)
            if connect is not None:
                await connect()
        return devices, axes, detector, lamp

    # ------------------------------------------------------------------ Device

    def connect(self):
        """Start the rig's loop thread and build and connect the devices there."""
        require_bluesky()
        if self._loop is not None:
            return self
        loop = asyncio.new_event_loop()
        thread = threading.Thread(target=loop.run_forever, name="gonio-ophyd-rig", daemon=True)
        thread.start()
        self._loop, self._thread = loop, thread
        try:
            self.devices, self.axes, self.detector, self.lamp = self._run(self._build(), self.timeout, "connecting")
        except BaseException:
            self.close()
            raise
        return self

    def identify(self) -> dict:
        identity = dict(getattr(self.devices, "identity", None) or {})
        identity.setdefault("model", type(self.devices).__name__)
        identity.setdefault("protocol", "ophyd-async")
        identity["ophyd_rig"] = self.source
        return {key: (value if isinstance(value, (str, int, float, bool)) or value is None else str(value))
                for key, value in identity.items()}

    def home(self, timeout=None):
        """The devices' own ``home()`` when they have one (a wire rig's HOME), else a move to the home pose."""
        home = getattr(self.devices, "home", None)
        if home is not None and inspect.iscoroutinefunction(home):
            self._run(home(), timeout or max(self.timeout, 60.0), "homing")
            self._last = None
            return
        self.move_to(self.rig.home_pose, timeout)

    def move_to(self, pose: Pose, timeout=None):
        """All four axes to ``pose`` (radians), together; refused like the rig's RJ if out of its reach."""
        if not isinstance(pose, Pose):
            raise TypeError(f"move_to needs a Pose, got {pose!r} (an unreachable cell has no pose)")
        reason = self.rig.check_pose(pose)
        degrees = pose.degrees()
        shown = " ".join(f"{d:g}" for d in degrees)
        if reason is not None:
            from .serial_rig import REASONS

            raise DeviceRejected(f"ophyd rig {self.source} refused MOVE to {shown} (degrees): {REASONS[reason]} "
                                 f"(RJ {reason})", reason)
        if timeout is None:
            start = self._last if self._last is not None else self.rig.home_pose
            timeout = max(self.rig.move_timeout(start, pose), self.timeout)
        self._last = None

        async def move():
            await asyncio.gather(*(axis.set(float(d)) for axis, d in zip(self.axes, degrees)))

        self._run(move(), timeout, f"moving to {shown} (degrees)")
        self._last = pose

    async def _expose(self, exposure_ms, mode):
        detector = self.detector
        if self._exposure != exposure_ms:
            await detector.exposure_ms.set(exposure_ms)
            self._exposure = exposure_ms
        if self._mode != mode:
            await detector.mode.set(mode)
            self._mode = mode
        await detector.trigger()
        values = await detector.read()

        def value(signal):
            return values[signal.name]["value"]

        counts = (float(value(detector.counts_r)), float(value(detector.counts_g)), float(value(detector.counts_b)))
        flags = Flag.SATURATED if value(detector.saturated) else Flag.NONE
        if not self._lamp_on:
            flags |= Flag.LAMP_OFF
        return Reading(counts, float(value(detector.dark)), float(value(detector.full_well)), float(exposure_ms),
                       int(value(detector.gain)), flags, float(values[detector.counts_r.name]["timestamp"]))

    def _reading(self, exposure_ms, mode):
        exposure = float(exposure_ms)
        if not (math.isfinite(exposure) and exposure > 0):
            raise ValueError(f"exposure {exposure_ms!r} ms must be a positive number")
        self._mode = self._mode if self._mode == mode else None
        return self._run(self._expose(exposure, mode), self.timeout + exposure / 1000.0,
                         f"{'REF' if mode == 'reference' else 'MEAS'} (exposure {exposure:g} ms)")

    def measure(self, exposure_ms) -> Reading:
        return self._reading(exposure_ms, "sample")

    def reference(self, exposure_ms) -> Reading:
        return self._reading(exposure_ms, "reference")

    def set_lamp(self, on: bool):
        if self.lamp is None:
            if on:
                self._lamp_on = True
                return
            raise DeviceRejected(f"ophyd rig {self.source}: no lamp device (the [ophyd] table's lamp = false), so "
                                 "no lamp-off dark reading; name the lamp device", "BADARG")
        self._run(_awaited(self.lamp.set, bool(on)), self.timeout, f"switching the lamp {'on' if on else 'off'}")
        self._lamp_on = bool(on)

    def status(self) -> Status:
        return Status(False, Flag.NONE if self._lamp_on else Flag.LAMP_OFF)

    def position(self) -> Pose:
        async def where():
            degrees = []
            for axis in self.axes:
                locate = getattr(axis, "locate", None)
                if locate is not None:
                    degrees.append(float((await locate())["readback"]))
                else:
                    reading = await axis.read()
                    degrees.append(float(next(iter(reading.values()))["value"]))
            return degrees

        return Pose.from_degrees(self._run(where(), self.timeout, "reading the positions"))

    def stop(self):
        async def stop():
            await asyncio.gather(*(axis.stop() for axis in self.axes if hasattr(axis, "stop")))

        self._last = None
        self._run(stop(), self.timeout, "stopping the axes")

    def close(self):
        """Close the devices (their ``close()``, when they have one) and end the loop thread."""
        loop, thread = self._loop, self._thread
        if loop is None:
            return
        try:
            closer = getattr(self.devices, "close", None)
            if closer is not None:
                async def close():
                    result = closer()
                    if inspect.isawaitable(result):
                        await result

                try:
                    self._run(close(), self.timeout, "closing")
                except DeviceError:
                    pass
        finally:
            self._loop = self._thread = None
            self.devices, self.axes, self.detector, self.lamp = None, (), None, None
            loop.call_soon_threadsafe(loop.stop)
            thread.join(5.0)
            if not thread.is_alive():
                loop.close()

    def __repr__(self):
        return f"OphydRig({self.source!r})"


__all__ = ["BlueskyMissing", "DEFAULT_TIMEOUT_S", "EXTRA", "OphydConfig", "OphydRig", "SCHEME", "device_factory",
           "is_ophyd_device", "load_ophyd_config", "ophyd_device", "require_bluesky", "resolve_factory"]
