"""The configuration of an ophyd-async rig (the ``[ophyd]`` table of a rig file) and the extra it needs.

:func:`load_ophyd_config` reads and checks a rig file with an ``[ophyd]``
table (the table's keys: :mod:`gonio.devices.ophyd_rig`), importing nothing;
:func:`resolve_factory` imports the factory it names; :func:`ophyd_device`
turns ``ophyd:RIG.toml`` into the form a run records (``ophyd:`` + the
absolute path).  :func:`require_bluesky` raises :class:`BlueskyMissing`,
naming ``pip install gonio[bluesky]``, when bluesky or ophyd-async is not
installed: this module never imports them, so ``import gonio`` works without.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import GonioError
from ..files import read_text
from .base import AXES
from .rig_file import MAX_FILE_BYTES, RigConfigError, rig_fields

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


# ---------------------------------------------------------------------------
# The configuration: the [ophyd] table of a rig file

#: Prefix of a device that is an OphydRig configured by a rig file: ``ophyd:RIG.toml``.
SCHEME = "ophyd:"
_OPHYD_KEYS = ("factory", "args", "axes", "detector", "lamp", "timeout")
_FACTORY = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")
_PATH = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
#: Seconds an exposure or a move may take unless the file says otherwise.
DEFAULT_TIMEOUT_S = 60.0
MAX_TIMEOUT_S = 3600.0
DEFAULT_AXES = {axis: f"axes.{axis}" for axis in AXES}


@dataclass(frozen=True)
class OphydConfig:
    """A rig file's geometry (``rig``, a RigModel) and its ``[ophyd]`` table, checked."""

    source: str
    rig: object
    factory: str
    args: dict = field(default_factory=dict)
    axes: dict = field(default_factory=lambda: dict(DEFAULT_AXES))
    detector: str = "detector"
    lamp: str | None = "lamp"
    timeout: float = DEFAULT_TIMEOUT_S


def _ophyd_table(source, table):
    """The checked fields of an ``[ophyd]`` table (RigConfigError naming the key otherwise)."""
    if not isinstance(table, dict):
        raise RigConfigError(source, "ophyd", f"expected a table with keys {', '.join(_OPHYD_KEYS)}")
    for key in table:
        if key not in _OPHYD_KEYS:
            raise RigConfigError(source, f"ophyd.{key}", f"unknown key; accepted: {', '.join(_OPHYD_KEYS)}")
    factory = table.get("factory")
    if not isinstance(factory, str) or not _FACTORY.match(factory):
        raise RigConfigError(source, "ophyd.factory", f"expected \"package.module:function\" (a function returning "
                                                      f"the rig's ophyd-async devices), got {factory!r}")
    args = table.get("args", {})
    if not isinstance(args, dict):
        raise RigConfigError(source, "ophyd.args", f"expected a table of the factory's keyword arguments, got {args!r}")
    axes = table.get("axes", DEFAULT_AXES)
    if not isinstance(axes, dict) or set(axes) != set(AXES):
        raise RigConfigError(source, "ophyd.axes", f"expected a table with exactly the keys {', '.join(AXES)}, each "
                                                   "the attribute path of that axis' device, got "
                                                   f"{sorted(axes) if isinstance(axes, dict) else axes!r}")
    for name, path in axes.items():
        if not isinstance(path, str) or not _PATH.match(path):
            raise RigConfigError(source, f"ophyd.axes.{name}", f"expected an attribute path like "
                                                               f"\"axes.{name}\", got {path!r}")
    detector = table.get("detector", "detector")
    if not isinstance(detector, str) or not _PATH.match(detector):
        raise RigConfigError(source, "ophyd.detector", f"expected an attribute path like \"detector\", got "
                                                       f"{detector!r}")
    lamp = table.get("lamp", "lamp")
    if lamp is False:
        lamp = None
    elif not isinstance(lamp, str) or not _PATH.match(lamp):
        raise RigConfigError(source, "ophyd.lamp", f"expected an attribute path like \"lamp\", or false (no lamp), "
                                                   f"got {lamp!r}")
    timeout = table.get("timeout", DEFAULT_TIMEOUT_S)
    if (isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not math.isfinite(timeout)
            or not 0 < timeout <= MAX_TIMEOUT_S):
        raise RigConfigError(source, "ophyd.timeout", f"expected a number of seconds in (0, {MAX_TIMEOUT_S:g}], "
                                                      f"got {timeout!r}")
    return {"factory": factory, "args": dict(args), "axes": dict(axes), "detector": detector, "lamp": lamp,
            "timeout": float(timeout)}


def load_ophyd_config(path) -> OphydConfig:
    """The rig file at ``path`` as an :class:`OphydConfig`; RigConfigError naming the key if it is not one.

    Nothing is imported: :func:`resolve_factory` does that.
    """
    from .rig_model import RigModel

    path = Path(path)
    source = str(path)
    text = read_text(path, lambda message: RigConfigError(path, None, message), max_bytes=MAX_FILE_BYTES)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise RigConfigError(source, None, f"not valid TOML ({error})") from None
    except RecursionError:
        raise RigConfigError(source, None, "nested too deeply to be a rig file") from None
    if "ophyd" not in data:
        raise RigConfigError(source, "ophyd", "missing: a rig reached through ophyd-async names its devices' "
                                              "factory there ([ophyd] factory = \"package.module:function\")")
    rig = RigModel(**rig_fields(data, source, home_required=True))
    return OphydConfig(source, rig, **_ophyd_table(source, data["ophyd"]))


def resolve_factory(spec, source="<factory>"):
    """The callable that ``"package.module:function"`` names (RigConfigError if it cannot be imported)."""
    module_name, _, name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except GonioError:
        raise  # e.g. BlueskyMissing: the factory's module needs the extra
    except ImportError as error:
        raise RigConfigError(source, "ophyd.factory", f"cannot import {module_name!r} ({error})") from None
    factory = getattr(module, name, None)
    if not callable(factory):
        raise RigConfigError(source, "ophyd.factory", f"{module_name!r} has no function {name!r}")
    return factory


def is_ophyd_device(device) -> bool:
    """Whether a run's device names an OphydRig (``ophyd:RIG.toml``)."""
    return isinstance(device, str) and device.startswith(SCHEME)


def ophyd_device(device) -> str:
    """``ophyd:`` + the absolute path of the rig file ``device`` names, once the file is checked.

    The form a run records, so that it resumes from any folder.  A file that
    is not a rig file with an ``[ophyd]`` table is a RigConfigError.
    """
    if not is_ophyd_device(device):
        raise RigConfigError(device, None, f"an ophyd-async rig is given as {SCHEME}RIG.toml")
    text = device[len(SCHEME):]
    if not text:
        raise RigConfigError(device, None, f"no rig file after {SCHEME!r}: give {SCHEME}RIG.toml")
    path = Path(text).expanduser().resolve()
    load_ophyd_config(path)
    return f"{SCHEME}{path}"


__all__ = ["BlueskyMissing", "DEFAULT_AXES", "DEFAULT_TIMEOUT_S", "EXTRA", "MAX_TIMEOUT_S", "OphydConfig", "SCHEME",
           "is_ophyd_device", "load_ophyd_config", "ophyd_device", "require_bluesky", "resolve_factory"]
