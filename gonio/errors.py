"""The root of every error gonio raises on purpose.

Each layer has its own error classes (:class:`~gonio.devices.base.DeviceError`,
:class:`~gonio.acquisition.plan_file.PlanError`, :class:`~gonio.acquisition.store.StoreError`,
...), and every one of them derives from :class:`GonioError`, combined with the
builtin that fits (``ValueError`` for bad input, ``RuntimeError`` for a device
or an engine that cannot go on, ``KeyError`` for an unknown id), as ophyd's
errors derive from ``OpException``.  So a caller can catch everything gonio
means to say with one ``except GonioError``, and a caller that only knows the
builtins still catches what it expects::

    from gonio.errors import GonioError

    try:
        plan = read_plan(path)
    except GonioError as error:     # PlanError is also a ValueError
        print(f"gonio: error: {error}")

An exception that is *not* a :class:`GonioError` is a bug, and is reported as one.
"""

from __future__ import annotations

__all__ = ["GonioError"]


class GonioError(Exception):
    """Something gonio cannot do as asked; the message says what was wrong and what is accepted."""
