"""gonio on Bluesky: ophyd-async devices for a gonio rig, and gonio plans as Bluesky plans (issue 15).

Bluesky and ophyd-async are an optional extra (``pip install gonio[bluesky]``):
``import gonio`` and every core command work without them.  This package
imports them lazily: ``import gonio.bluesky`` always works, and the first use
of a name that needs them (``gonio.bluesky.connect_rig``, or importing
``gonio.bluesky.rig_devices``) raises :class:`BlueskyMissing`, a
:class:`~gonio.errors.GonioError` that names the extra to install::

    from gonio.bluesky import connect_rig           # needs gonio[bluesky]
    devices = await connect_rig("socket://127.0.0.1:7777")

Modules:

- :mod:`gonio.bluesky.rig_devices`: the ophyd-async face of a protocol-v1 rig
  over the wire (``GonioAxis``, ``GonioDetector``, ``RigDevices``,
  ``connect_rig``);
- :mod:`gonio.bluesky.detector`: the detector interface both rigs share
  (exposure, mode, counts, reflectance and its sigma);
- :mod:`gonio.bluesky.sim_optics`: ophyd-async's own simulated motors with a
  detector fed by gonio's simulator optics, in process (``sim_optics_rig``);
- :mod:`gonio.bluesky.plans`: ``brdf_scan`` (a step scan on any ophyd-async
  axes and detector) and ``brdf_fly`` (a fly scan on a gonio rig's flyer);
- :mod:`gonio.bluesky.flyer`: a protocol-v1 rig as a Bluesky flyer
  (``RigFlyer``, ``connect_rig(url).flyer``);
- :mod:`gonio.bluesky.callback`: ``GonioCallback``, the documents into
  gonio's store and online reconstruction;
- :mod:`gonio.bluesky.errors`: the exceptions a device error surfaces as.

The other direction, a Bluesky rig under gonio's own engine, is
:class:`gonio.devices.ophyd_rig.OphydRig` (``gonio acquire --device ophyd:RIG.toml``).
"""

from __future__ import annotations

import importlib

from ..devices.ophyd_config import BlueskyMissing, require_bluesky

#: Public names of the submodules, loaded on first use (each needs the extra).
_LAZY = {
    "GonioAxis": "rig_devices",
    "GonioDetector": "rig_devices",
    "GonioLamp": "rig_devices",
    "RigAxes": "rig_devices",
    "RigDevices": "rig_devices",
    "connect_rig": "rig_devices",
    "BrdfDetector": "detector",
    "sim_optics_rig": "sim_optics",
    "brdf_scan": "plans",
    "brdf_fly": "plans",
    "RigFlyer": "flyer",
    "GonioCallback": "callback",
}

__all__ = ["BlueskyMissing", "require_bluesky", *_LAZY]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    require_bluesky()
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
