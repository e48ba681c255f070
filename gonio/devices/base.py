"""The Device interface every rig implements, and the values it trades in.

Modelled on ophyd's small protocols: a device can be identified, homed,
moved to a pose (returning once the axes have settled, or raising with the
reason), asked for a reading and its status, stopped and closed.  The run
engine (``gonio.acquisition``) talks only to this interface, so a simulator,
a serial rig and any future transport are interchangeable.

Angles are radians inside gonio; degrees only on the wire and in files a
person edits.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field

from ..errors import GonioError
from .protocol import Flag

AXES = ("light_azimuth", "light_elevation", "sensor_azimuth", "sensor_elevation")


@dataclass(frozen=True)
class Pose:
    """Arm angles in radians: ``(light_azimuth, light_elevation, sensor_azimuth, sensor_elevation)``."""

    light_azimuth: float
    light_elevation: float
    sensor_azimuth: float
    sensor_elevation: float

    def as_tuple(self):
        return (self.light_azimuth, self.light_elevation, self.sensor_azimuth, self.sensor_elevation)

    def degrees(self):
        return tuple(math.degrees(a) for a in self.as_tuple())

    @classmethod
    def from_degrees(cls, *angles):
        if len(angles) == 1:
            angles = tuple(angles[0])
        return cls(*(math.radians(float(a)) for a in angles))


@dataclass(frozen=True)
class Status:
    busy: bool
    flags: Flag

    @property
    def homed(self):
        return Flag.NOT_HOMED not in self.flags

    @property
    def faults(self):
        return self.flags & Flag.faults()


@dataclass(frozen=True)
class Reading:
    """One exposure: raw counts and what is needed to turn them into reflectance."""

    counts: tuple[float, float, float]
    dark: float
    full_well: float
    exposure_ms: float
    gain: int
    flags: Flag
    time: float = field(default=0.0)  # host clock (time.time()) when the reply arrived

    @property
    def saturated(self):
        return Flag.SATURATED in self.flags


class DeviceError(GonioError, RuntimeError):
    """A device failed; ``transcript`` holds the last lines exchanged, for the report."""

    def __init__(self, message, transcript=()):
        self.transcript = tuple(transcript)
        if self.transcript:
            message = message + "\n  last lines:\n" + "\n".join(f"    {line}" for line in self.transcript)
        super().__init__(message)


class DeviceTimeout(DeviceError):
    """No valid reply in time (after the retries), or a move did not settle in time."""


class DeviceRejected(DeviceError):
    """The device refused a command; ``reason`` is the protocol's reject code."""

    def __init__(self, message, reason, transcript=()):
        self.reason = reason
        super().__init__(message, transcript)


class DeviceFault(DeviceError):
    """The device reports a latched fault (limit, stall, lamp); ``flags`` names it."""

    def __init__(self, message, flags, transcript=()):
        self.flags = flags
        super().__init__(message, transcript)


class DeviceConnectionError(DeviceError):
    """The port could not be opened, or went away and did not come back."""


class Device(abc.ABC):
    """What the run engine needs of a rig."""

    @abc.abstractmethod
    def connect(self): ...

    @abc.abstractmethod
    def identify(self) -> dict: ...

    @abc.abstractmethod
    def home(self, timeout: float | None = None): ...

    @abc.abstractmethod
    def move_to(self, pose: Pose, timeout: float | None = None): ...

    @abc.abstractmethod
    def measure(self, exposure_ms: float) -> Reading: ...

    @abc.abstractmethod
    def reference(self, exposure_ms: float) -> Reading: ...

    @abc.abstractmethod
    def set_lamp(self, on: bool): ...

    @abc.abstractmethod
    def status(self) -> Status: ...

    @abc.abstractmethod
    def position(self) -> Pose: ...

    @abc.abstractmethod
    def stop(self): ...

    @abc.abstractmethod
    def close(self): ...

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()
        return False
