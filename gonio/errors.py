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
A message is one line: :func:`one_line` folds one built from multi-line text
(a child process's stderr, a wrapped exception).
"""

from __future__ import annotations

__all__ = ["MAX_MESSAGE", "GonioError", "one_line"]

#: The longest error message line; a longer one (a wrapped exception's text) is cut there.
MAX_MESSAGE = 2000


def one_line(text, limit=MAX_MESSAGE) -> str:
    """``text`` on one line: its lines stripped and joined with `` | ``, cut to ``limit`` characters."""
    joined = " | ".join(line.strip() for line in str(text).splitlines() if line.strip())
    return joined if len(joined) <= limit else joined[:limit - 3] + "..."


class GonioError(Exception):
    """Something gonio cannot do as asked; the message says what was wrong and what is accepted."""
