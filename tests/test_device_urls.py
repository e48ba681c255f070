"""Device URLs outside the API: the link and ``gonio acquire --device`` take the allow-list too (test schemes allowed).

A regular file, a folder or a FIFO given as the rig's port is refused
before anything is opened or the store is touched; ``loop://`` still works
for the tests.  The API's side is in test_api_hostile.
"""

from __future__ import annotations

import os

import pytest

from gonio.devices.base import DeviceConnectionError
from gonio.devices.link import SerialLink
from gonio.devices.urls import DeviceUrlError

from cli_support import assert_one_line_error, run_gonio


@pytest.fixture
def bait(tmp_path):
    (tmp_path / "passwd").write_text("root:x:0:0\n")
    (tmp_path / "folder").mkdir()
    os.mkfifo(tmp_path / "fifo")
    return tmp_path


def test_gonio_acquire_refuses_a_file_as_the_device_in_one_line(bait):
    for device, words in ((bait / "passwd", ["regular file"]), (bait / "fifo", ["FIFO"]),
                          (bait / "folder", ["folder"]), ("hwgrep://.*", ["hwgrep://"]),
                          ("socket://127.0.0.1:0", ["port 0"])):
        result = run_gonio("acquire", "--device", device, "--db", bait / "store.sqlite", "--run", "1", timeout=120)
        assert_one_line_error(result, str(device), *words, "socket://HOST:PORT")
    assert sorted(p.name for p in bait.iterdir()) == ["fifo", "folder", "passwd"]  # no store was made
    assert (bait / "passwd").read_text() == "root:x:0:0\n"


def test_the_link_checks_the_url_when_built_and_a_path_when_opened(bait):
    with pytest.raises(DeviceUrlError, match="file://"):
        SerialLink("file:///etc/passwd")
    with pytest.raises(DeviceUrlError, match="relative path"):
        SerialLink("ttyUSB0")
    link = SerialLink(str(bait / "passwd"))  # a path may appear later (a pty): checked when opened
    with pytest.raises(DeviceConnectionError, match="regular file"):
        link.open()
    assert not link.is_open and (bait / "passwd").read_text() == "root:x:0:0\n"
    loop = SerialLink("loop://")
    loop.open()
    assert loop.is_open
    loop.close()


@pytest.mark.parametrize(("url", "local"), [
    ("socket://127.0.0.1:7777", True), ("socket://localhost:7777", True), ("socket://[::1]:7777", True),
    ("loop://", True), ("SOCKET://LocalHost:7777", True), ("socket://10.0.0.2:7777", False),
    ("socket://rig.lab.example:7777", False),
    ("rfc2217://127.0.0.1:7777", False), ("/dev/ttyUSB0", False), ("/dev/pts/3", False)])
def test_a_rig_on_this_machine_is_told_from_a_serial_line_or_the_network(url, local):
    """connect_rig runs the exchanges inline only where they return at once (the simulator on loopback)."""
    from gonio.devices.urls import is_on_this_machine

    assert is_on_this_machine(url) is local


def test_a_scheme_in_capitals_is_read_as_pyserial_reads_it():
    """``SOCKET://`` opens a socket in pyserial: the allow-list checks it as a socket URL, not as garbage."""
    from gonio.devices.urls import check_device_url

    assert check_device_url("SOCKET://127.0.0.1:7777") == "SOCKET://127.0.0.1:7777"
    assert check_device_url("Rfc2217://rig.lab.example:2217") == "Rfc2217://rig.lab.example:2217"
    with pytest.raises(DeviceUrlError, match="port 0"):
        check_device_url("SOCKET://127.0.0.1:0")
    with pytest.raises(DeviceUrlError, match="nothing after the port"):
        check_device_url("SOCKET://127.0.0.1:7777/?logging=debug")
