"""The errors the service raises for a request it refuses, with the HTTP status each maps to.

:func:`gonio.api.app.create_app` answers a :class:`ServiceError` with its
``status`` and ``{"detail": message, **extra}``::

    raise ServiceError(404, "no device with id 7; GET /devices lists them")
"""

from __future__ import annotations

from ..errors import GonioError


class ServiceError(GonioError):
    """A request the service refuses; ``status`` is the HTTP status, the message says why and what is accepted."""

    def __init__(self, status, message, **extra):
        super().__init__(message)
        self.status = status
        self.extra = extra


class UnknownDevice(ServiceError):
    """No device has that id (404)."""

    def __init__(self, device_id):
        super().__init__(404, f"no device with id {device_id}; GET /devices lists them")
        self.device_id = device_id


class NoEstimate(ServiceError):
    """A run has no reconstructed table yet (409); the message says when it will."""

    def __init__(self, message):
        super().__init__(409, message)


__all__ = ["NoEstimate", "ServiceError", "UnknownDevice"]
