"""``OphydRig``: a gonio :class:`~gonio.devices.base.Device` on ophyd-async devices (issue 15).

This module needs bluesky and ophyd-async only once an OphydRig connects;
importing it does not (``import gonio`` must work without the extra).
:func:`require_bluesky` raises :class:`BlueskyMissing`, naming
``pip install gonio[bluesky]``, when they are not installed.
"""

from __future__ import annotations

import importlib.util

from ..errors import GonioError

#: What a user installs to get the Bluesky and ophyd-async parts of gonio.
EXTRA = "pip install gonio[bluesky]"
_MODULES = ("bluesky", "ophyd_async")


class BlueskyMissing(GonioError, ImportError):
    """Bluesky or ophyd-async is not installed (or fails to import); the message says what to install."""

    def __init__(self, detail=None):
        what = f" ({detail})" if detail else ""
        super().__init__(f"this needs the optional packages bluesky and ophyd-async, which are not "
                         f"installed or do not import{what}: {EXTRA}")


def require_bluesky():
    """Raise :class:`BlueskyMissing` unless bluesky and ophyd-async can be imported (nothing is imported)."""
    missing = []
    for name in _MODULES:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(name)
    if missing:
        raise BlueskyMissing(f"missing: {', '.join(missing)}")
