"""Which port URLs a rig can be: the allow-list every device URL from a user is checked against.

pyserial's :func:`serial.serial_for_url` accepts far more than a rig's port:
``spy://`` opens its ``?file=`` for writing as soon as the URL is parsed,
``hwgrep://`` and ``alt://`` pick other handlers, and a plain path may name
any file.  :func:`check_device_url` accepts only

- ``socket://HOST:PORT`` and ``rfc2217://HOST:PORT`` (port 1..65535, HOST a
  host name or an IP address, ``[...]`` for IPv6; no path, query, fragment or
  user part: pyserial's options are not needed to reach a rig);
- the absolute path of a terminal device: a character device (``os.stat``,
  symlinks followed as for ``/dev/serial/by-id/...``) that the kernel counts
  as a tty (``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``/dev/ttyS0``, a pty
  ``/dev/pts/N``);
- ``loop://`` and ``spy://...`` only with ``allow_test_schemes=True`` (tests,
  the library and the CLI; never the API).

Nothing is opened, created or read while checking: a path is only
``stat``-ed (and, on Linux, its device number looked up in ``/sys/dev/char``
and ``/proc/devices``)::

    from gonio.devices.urls import check_device_url, DeviceUrlError

    check_device_url("socket://127.0.0.1:7777")        # returned as given
    check_device_url("/etc/passwd")                    # DeviceUrlError: a regular file, not a port
    check_device_url("loop://", allow_test_schemes=True)
"""

from __future__ import annotations

import ipaddress
import os
import re
import stat
from pathlib import Path

from ..errors import GonioError

#: Longest device URL accepted (a /dev/serial/by-id/ path is about 100 characters).
MAX_URL_LENGTH = 500
#: What a device URL may be, for error messages.
ACCEPTED = ("accepted: socket://HOST:PORT, rfc2217://HOST:PORT (port 1-65535, no options) or the path of a "
            "serial terminal device (/dev/ttyUSB0, /dev/ttyACM0, /dev/serial/by-id/..., a pty /dev/pts/N)")
#: Schemes only tests may use (pyserial's loopback and its logging wrapper).
TEST_SCHEMES = ("loop", "spy")

_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")
#: The scheme in any case, as pyserial's serial_for_url reads it.
_NETWORK = re.compile(r"^(?P<scheme>(?i:socket|rfc2217))://(?P<host>\[[^\]/?#@]*\]|[^:/?#@\[\]]*):(?P<port>[0-9]{1,5})$")
_PTY_MAJORS = range(136, 144)  # Unix98 pty slaves (/dev/pts/N)
_NOT_A_PORT_MAJOR = 5  # /dev/tty, /dev/console, /dev/ptmx: the service's own terminal, not a rig


class DeviceUrlError(GonioError, ValueError):
    """A device URL that is not a rig's port; the message names the URL, what is wrong and what is accepted."""

    def __init__(self, url, problem):
        super().__init__(f"device {_shown(url)} {problem}; {ACCEPTED}")
        self.url = url
        self.problem = problem


def _shown(url):
    text = repr(url)
    return text if len(text) <= 120 else text[:100] + f"...' ({len(url)} characters)"


def _check_host(url, host):
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise DeviceUrlError(url, f"has host {host!r}, not an IPv6 address") from None
        return
    if not host:
        raise DeviceUrlError(url, "has no host")
    try:
        ipaddress.IPv4Address(host)
        return
    except ValueError:
        pass
    labels = host.rstrip(".").split(".")
    if len(host) > 253 or not all(_HOST_LABEL.match(label) for label in labels) or labels[-1].isdigit():
        raise DeviceUrlError(url, f"has host {host!r}, neither a host name nor an IP address")


def _check_network(url):
    match = _NETWORK.match(url)
    if match is None:
        raise DeviceUrlError(url, "is not SCHEME://HOST:PORT with nothing after the port")
    _check_host(url, match["host"])
    port = int(match["port"])
    if not 1 <= port <= 65535:
        raise DeviceUrlError(url, f"has port {port}, not in 1..65535")
    return url


def _is_tty_device(st):
    """Whether a character device is a terminal, by its device number (Linux); True where that is unknown."""
    major, minor = os.major(st.st_rdev), os.minor(st.st_rdev)
    if major == _NOT_A_PORT_MAJOR:
        return False
    if major in _PTY_MAJORS:
        return True
    sysfs = Path("/sys/dev/char")
    if not sysfs.is_dir():
        return True  # not Linux: a character device is as far as we can tell
    entry = sysfs / f"{major}:{minor}"
    if entry.exists():
        return os.path.basename(os.path.realpath(entry / "subsystem")) == "tty"
    try:
        text = Path("/proc/devices").read_text(encoding="ascii", errors="replace")
    except OSError:
        return False
    chars = text.split("Block devices:")[0]
    names = [parts[1] for parts in (line.split() for line in chars.splitlines()) if len(parts) == 2
             and parts[0] == str(major)]
    return any(name == "pts" or name.startswith("tty") for name in names)


def _check_path(url):
    if not url.startswith("/"):
        raise DeviceUrlError(url, "is a relative path; give the device's absolute path")
    try:
        st = os.stat(url)
    except FileNotFoundError:
        raise DeviceUrlError(url, "does not exist") from None
    except OSError as error:
        raise DeviceUrlError(url, f"cannot be looked up ({error.strerror or error})") from None
    except ValueError:
        raise DeviceUrlError(url, "is not a usable path") from None
    mode = st.st_mode
    if stat.S_ISREG(mode):
        raise DeviceUrlError(url, "is a regular file, not a serial port")
    if stat.S_ISDIR(mode):
        raise DeviceUrlError(url, "is a folder, not a serial port")
    if stat.S_ISFIFO(mode):
        raise DeviceUrlError(url, "is a FIFO, not a serial port")
    if not stat.S_ISCHR(mode):
        raise DeviceUrlError(url, "is not a character device (a serial port is one)")
    if not _is_tty_device(st):
        raise DeviceUrlError(url, "is a character device but not a serial terminal")
    return url


def check_device_url(url, *, allow_test_schemes=False, check_path=True) -> str:
    """``url`` if a rig can be behind it (module docstring), else :class:`DeviceUrlError`.

    ``allow_test_schemes``: also accept ``loop://`` and ``spy://`` (tests,
    the CLI; never the API).  ``check_path=False`` checks a path's form only
    (absolute), not what it names: for a port that may appear later, e.g. a
    link built before its pty exists; it is checked again when opened.
    """
    if not isinstance(url, str):
        raise DeviceUrlError(url, f"is a {type(url).__name__}, not a string")
    if len(url) > MAX_URL_LENGTH:
        raise DeviceUrlError(url, f"is {len(url):,} characters long, longer than {MAX_URL_LENGTH}")
    if not url or url != url.strip() or any(ord(ch) < 32 or ord(ch) == 127 for ch in url):
        raise DeviceUrlError(url, "is empty or has surrounding blanks or control characters")
    scheme, sep, _ = url.partition("://")
    if sep:
        scheme = scheme.lower()
        if scheme in ("socket", "rfc2217"):
            return _check_network(url)
        if scheme in TEST_SCHEMES:
            if allow_test_schemes:
                return url
            raise DeviceUrlError(url, f"uses {scheme}://, which only tests may use")
        raise DeviceUrlError(url, f"uses scheme {scheme}://, which is not a rig's port")
    if not check_path:
        if not url.startswith("/"):
            raise DeviceUrlError(url, "is a relative path; give the device's absolute path")
        return url
    return _check_path(url)


def is_on_this_machine(url) -> bool:
    """Whether the rig at ``url`` answers from this machine: ``loop://``, or ``socket://`` to a loopback
    address or ``localhost`` (where gonio's simulator listens).  Not a serial line, ``rfc2217://`` or a
    rig elsewhere on the network, whose exchanges take milliseconds and exposures as long as they last."""
    if str(url).lower().startswith("loop://"):
        return True
    match = _NETWORK.match(str(url))
    if match is None or match["scheme"].lower() != "socket":
        return False
    host = match["host"].strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


__all__ = ["ACCEPTED", "DeviceUrlError", "MAX_URL_LENGTH", "TEST_SCHEMES", "check_device_url", "is_on_this_machine"]
