"""Bluesky and ophyd-async stay optional: gonio imports and its core commands run without them (issue 15 (d)).

Each check runs in a child Python whose ``sitecustomize`` makes ``bluesky``
and ``ophyd_async`` (and their submodules) unimportable, as on a machine
without the ``gonio[bluesky]`` extra: every gonio module outside
``gonio.bluesky`` imports without pulling them in, ``gonio --help`` and a
core command work, and what needs them fails with one clear line naming
``pip install gonio[bluesky]``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from importlib import resources

import pytest

from gonio.self_command import gonio_command

BLOCKER = textwrap.dedent('''
    """Test sitecustomize: bluesky and ophyd-async are "not installed"."""
    import sys

    class _Blocked:
        NAMES = ("bluesky", "ophyd_async")

        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.NAMES:
                raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
            return None

    sys.meta_path.insert(0, _Blocked())
''')

CHECK = textwrap.dedent('''
    import importlib, pkgutil, sys
    import gonio
    from gonio.errors import GonioError
    try:
        import bluesky  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the blocker did not block")
    skipped = []
    for info in pkgutil.walk_packages(gonio.__path__, "gonio."):
        if info.name.startswith("gonio.bluesky.") or info.name.endswith("__main__"):
            continue
        importlib.import_module(info.name)
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("bluesky", "ophyd_async"))
    assert not leaked, leaked
    import gonio.bluesky
    from gonio.bluesky import BlueskyMissing
    for attempt in (lambda: gonio.bluesky.connect_rig, lambda: importlib.import_module("gonio.bluesky.rig_devices"),
                    lambda: importlib.import_module("gonio.bluesky.sim_optics")):
        try:
            attempt()
        except BlueskyMissing as error:
            assert isinstance(error, GonioError) and "pip install gonio[bluesky]" in str(error), error
        else:
            raise SystemExit("no BlueskyMissing")
    from gonio.devices.ophyd_rig import OphydRig
    from gonio.devices.rig_model import RigModel
    try:
        OphydRig("gonio.bluesky.sim_optics:sim_optics_rig", RigModel.default()).connect()
    except BlueskyMissing as error:
        assert "pip install gonio[bluesky]" in str(error)
    else:
        raise SystemExit("OphydRig connected without ophyd-async")
    print("ok")
''')


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    folder = tmp_path_factory.mktemp("no-bluesky")
    (folder / "sitecustomize.py").write_text(BLOCKER, encoding="utf-8")
    paths = [str(folder), *(p for p in sys.path if p)]
    return dict(os.environ, PYTHONPATH=os.pathsep.join(paths))


def run(command, env, cwd=None):
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=120, cwd=cwd)


def test_every_core_module_imports_without_bluesky_and_the_extra_is_named_where_needed(env):
    result = run([sys.executable, "-c", CHECK], env)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


def test_gonio_help_and_a_core_command_work_without_bluesky(env, tmp_path):
    result = run(gonio_command("--help"), env)
    assert result.returncode == 0 and "acquire" in result.stdout, result.stderr
    result = run(gonio_command("acquire", "--help"), env)
    assert result.returncode == 0 and "ophyd:RIG.toml" in result.stdout, result.stderr
    result = run(gonio_command("plan", "--count", "30", "-o", tmp_path / "plan.json"), env)
    assert result.returncode == 0 and (tmp_path / "plan.json").exists(), result.stderr


def test_gonio_acquire_on_an_ophyd_rig_without_bluesky_is_one_clear_line(env, tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(resources.files("gonio.devices").joinpath("default_rig.toml").read_text(encoding="utf-8")
                   + '\n[ophyd]\nfactory = "gonio.bluesky.sim_optics:sim_optics_rig"\n', encoding="utf-8")
    (tmp_path / "plan.json").write_text("{}", encoding="utf-8")
    db = tmp_path / "runs.sqlite"
    result = run(gonio_command("acquire", "--device", f"ophyd:{rig}", "--plan", "plan.json", "--db", db), env,
                 cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gonio: error: ") and "pip install gonio[bluesky]" in lines[0]
    assert not db.exists(), "the store was touched before the missing extra was found"
