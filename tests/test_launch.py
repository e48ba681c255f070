"""The simulator launcher starts the installed gonio, whatever folder it is started from."""

from __future__ import annotations

import subprocess
import sys

from gonio.devices.serial_rig import SerialRig
from gonio.self_command import gonio_command
from gonio.sim.launch import simulator


def _shadowing_folder(path):
    """A ``gonio`` folder that breaks any process which imports it instead of the real package."""
    fake = path / "gonio"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise ImportError('the shadowing gonio folder was imported')\n")
    (fake / "__main__.py").write_text("raise SystemExit('the shadowing gonio folder ran')\n")
    return fake


def test_a_gonio_folder_in_the_working_directory_would_shadow_plain_python_m(tmp_path):
    _shadowing_folder(tmp_path)
    plain = subprocess.run([sys.executable, "-m", "gonio", "--version"], cwd=tmp_path, capture_output=True, text=True)
    assert plain.returncode != 0  # what the launcher must not do
    ours = subprocess.run(gonio_command("--version"), cwd=tmp_path, capture_output=True, text=True)
    assert ours.returncode == 0, ours.stderr
    assert ours.stdout.startswith("gonio ")


def test_simulator_starts_from_a_folder_holding_a_gonio_folder(tmp_path, monkeypatch):
    _shadowing_folder(tmp_path)
    monkeypatch.chdir(tmp_path)
    with simulator("glossy-plastic", "--speed", 0) as (proc, url):
        rig = SerialRig(url)
        rig.connect()
        try:
            assert rig.identify()["protocol"] == 1
        finally:
            rig.close()
