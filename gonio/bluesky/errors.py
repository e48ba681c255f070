"""The exceptions a gonio device error surfaces as on the ophyd-async side.

ophyd-async users catch Python's own kinds: a move or exposure that did not
end in time is a ``TimeoutError`` (what ``asyncio.wait_for`` and ophyd-async's
own timeouts raise), a refused target a ``ValueError`` (what a motor's
``check_value`` raises for a position outside its limits), anything else the
rig reports (a stall, a limit switch, a lamp fault, a lost connection) a
``RuntimeError``.  Each carries gonio's
:class:`~gonio.devices.base.DeviceError` as ``__cause__`` and as
``device_error`` (None for a refusal checked before anything was sent), so
:class:`gonio.devices.ophyd_rig.OphydRig` turns it back into the same error,
and the same run events, as a serial rig's.  Bluesky's RunEngine wraps a
failed status in ``FailedStatus``, whose ``__cause__`` is one of these.

This module needs neither bluesky nor ophyd-async.
"""

from __future__ import annotations

from ..devices.base import DeviceError, DeviceRejected, DeviceTimeout


class RigError(Exception):
    """Base of the errors below; ``device_error`` is gonio's DeviceError behind it (or None)."""

    def __init__(self, message, device_error=None, reason=None):
        super().__init__(message)
        self.device_error = device_error
        #: The protocol's reject code (``RANGE``, ``BLOCKED``, ...) of a refusal, else None.
        self.reason = reason if reason is not None else getattr(device_error, "reason", None)


class RigTimeoutError(RigError, TimeoutError):
    """A move did not settle, or the rig did not answer, in time."""


class RigRejectedError(RigError, ValueError):
    """The rig refused the command (a target outside an axis' travel, a blocked pose, ...)."""


class RigFaultError(RigError, RuntimeError):
    """The rig reported a fault (stall, limit, lamp) or the connection failed."""


def surface(error: DeviceError) -> RigError:
    """The ophyd-facing exception for gonio's ``error`` (raise it ``from error``)."""
    if isinstance(error, DeviceTimeout):
        kind = RigTimeoutError
    elif isinstance(error, DeviceRejected):
        kind = RigRejectedError
    else:
        kind = RigFaultError
    return kind(str(error), error)


__all__ = ["RigError", "RigFaultError", "RigRejectedError", "RigTimeoutError", "surface"]
