"""Shared fixtures: the measured materials' MERL tables, and the reference rig and plans of the plan tests.

Tests that need a measured-looking table get the shipped material's file
from :func:`gonio.reconstruction.measured.table_path`: written into the
cache (``$GONIO_CACHE_DIR``, else ``~/.cache/gonio``, under
``tables/merl/``) the first time a test asks for it, never into the
repository; ``$GONIO_MERL_DIR`` still overrides the cache for a file it
holds.  Only a cache that cannot be written makes such a test skip (with
that hint).  Tests using these fixtures are marked ``tables``
automatically, so ``pytest -m "not tables"`` leaves them out.

Under CI (the ``CI`` environment variable set, as ``.ci/run`` runs) no test
may skip: a skip there means a table, a browser or a tool that CI should
have provided is missing, so every skip is turned into a failure with its
reason.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# The tests' helper modules get pytest's assertion messages (bluesky_support is also a plugin of the Bluesky tests).
pytest.register_assert_rewrite("bluesky_support", "run_support")

# The default prior (gonio.reconstruction.prior_store) is looked for in an empty folder of this session, so
# that a prior built on this machine does not change what the tests run: without one, commands default to
# method fast, as on a fresh machine; tests that need a prior train a small one or name it.
os.environ["GONIO_PRIOR_DIR"] = tempfile.mkdtemp(prefix="gonio-test-priors-")

HINT = "set GONIO_CACHE_DIR to a folder gonio may write its tables into"

_TABLE_FIXTURES = {"merl_dir", "merl_file", "merl_table"}
#: The seed paper's six materials (gonio.bench.common.SEED_MATERIALS).
SEED_MATERIALS = ("dark-red-paint", "green-fabric", "blue-metallic-paint", "gold-paint", "fruitwood-241",
                  "chrome-steel")


def _under_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _under_ci() and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI, where no test may skip: {reason}"


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _TABLE_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.tables)


def _table_path(name, cache=None) -> Path:
    from gonio.reconstruction import measured

    try:
        return measured.table_path("merl", name, cache=cache)
    except OSError as error:
        pytest.skip(f"the table cache cannot be written ({error}): {HINT}")


@pytest.fixture(scope="session")
def merl_file():
    """Factory: ``merl_file(name)`` is the path of the MERL material's ``.binary`` table (written on first use)."""
    return _table_path


@pytest.fixture(scope="session")
def merl_dir(merl_file) -> Path:
    """A folder holding the six seed materials' tables as ``<name>.binary`` (the cache's, unless
    ``$GONIO_MERL_DIR`` holds all six)."""
    folders = {merl_file(name).parent for name in SEED_MATERIALS}
    if len(folders) == 1:
        return folders.pop()
    from gonio.reconstruction import measured

    return {_table_path(name, measured.cache_dir() / "tables").parent for name in SEED_MATERIALS}.pop()


@pytest.fixture(scope="session")
def merl_table(merl_file):
    """Factory: ``merl_table(name)`` is that material's table read by ``read_merl``.

    Tables are read once per session and returned read-only, so a test that
    wants to modify one must copy it first (and cannot corrupt another test's
    input by accident).
    """
    from gonio.reconstruction.merl import read_merl

    cache = {}

    def get(name: str):
        if name not in cache:
            table = read_merl(merl_file(name))
            table.setflags(write=False)
            cache[name] = table
        return cache[name]

    return get


@pytest.fixture(scope="session")
def reference_rig():
    """The reference rig (:meth:`gonio.devices.rig_model.RigModel.default`)."""
    from gonio.devices.rig_model import RigModel

    return RigModel.default()


def _shared_plan(rate, seed):
    """``make_plan(rate, seed=seed)`` with read-only arrays: a test that wants to change it must copy it first."""
    from gonio.acquisition.planner import make_plan

    plan = make_plan(rate, seed=seed)
    for array in (plan.entry_ids, plan.cells, plan.poses_deg):
        array.setflags(write=False)
    return plan


@pytest.fixture(scope="session")
def reference_plan():
    """A 1 % plan on the reference rig (``make_plan(0.01, seed=3)``), made once per session."""
    return _shared_plan(0.01, seed=3)


@pytest.fixture(scope="session")
def small_plan():
    """A 0.1 % plan (``make_plan(0.001, seed=1)``, 878 entries) whose file the plan-file tests edit and break."""
    return _shared_plan(0.001, seed=1)


@pytest.fixture(scope="session")
def glossy_plastic_file(tmp_path_factory):
    """The built-in glossy-plastic written once as a MERL table, for simulators: one loads it in a fraction
    of the time it takes to build the material (about 1.5 s of CPU per simulator otherwise)."""
    from gonio.reconstruction.materials import builtin_table
    from gonio.reconstruction.merl import write_merl

    path = tmp_path_factory.mktemp("material") / "glossy-plastic.binary"
    write_merl(path, builtin_table("glossy-plastic"))
    return path
