"""The ``gonio`` command as a whole (gonio/cli/__init__.py): help, version, and one error table.

Every error a user can cause ends in one line ``gonio: error: ...`` on
stderr and status 2, never a traceback; each case runs the real command in a
subprocess (``python -m gonio``) as a user would.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cli_support import assert_one_line_error, run_gonio


def test_help_and_version():
    result = run_gonio("--help")
    assert result.returncode == 0
    for command in ("render", "eval", "trial", "bench"):
        assert command in result.stdout
    result = run_gonio("--version")
    assert result.returncode == 0 and result.stdout.startswith("gonio ")
    result = subprocess.run([sys.executable, "-m", "gonio.cli", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.startswith("gonio ")


def test_no_command_is_a_one_line_error():
    assert_one_line_error(run_gonio(), "COMMAND")
    assert_one_line_error(run_gonio("bench"), "BENCH")


def test_the_error_table():
    from gonio.acquisition.store import NotFound, StoreError
    from gonio.cli import EXIT_INTERRUPTED, EXIT_USAGE, exit_status
    from gonio.devices.base import DeviceConnectionError
    from gonio.reconstruction.merl import MerlFormatError

    for error in (NotFound("no run with id 9"), StoreError("x"), DeviceConnectionError("x"),
                  MerlFormatError("x.binary", "too short"), FileNotFoundError(2, "No such file or directory", "x"),
                  PermissionError("x")):
        assert exit_status(error) == EXIT_USAGE, error
    assert exit_status(KeyboardInterrupt()) == EXIT_INTERRUPTED
    for bug in (ValueError("x"), KeyError("x"), TypeError("x"), ZeroDivisionError()):
        assert exit_status(bug) is None  # a bug: main re-raises it, traceback and all


# --------------------------------------------------------------------------- user errors, one line each


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A folder of good and bad input files for the user-error walk."""
    from gonio.acquisition.planner import make_plan

    folder = tmp_path_factory.mktemp("inputs")
    make_plan(0.0005, seed=2).save(folder / "plan.json")
    text = (folder / "plan.json").read_text()
    (folder / "truncated.json").write_text(text[: len(text) // 2])
    (folder / "not-json.json").write_text("not json\n")
    (folder / "wrong-format.json").write_text('{"format": "something-else", "version": 1}\n')
    (folder / "rig.toml").write_text('name = "x"\n')
    (folder / "rig-syntax.toml").write_text("name = [\n")
    (folder / "short.binary").write_bytes(np.array([90, 90, 180], "<i4").tobytes() + b"\0" * 100)
    (folder / "tiny.binary").write_bytes(b"abc")
    (folder / "a-file").write_text("")
    (folder / "a-folder").mkdir()
    return folder


NOWHERE = "socket://127.0.0.1:1"  # nothing listens on port 1
#: (id, arguments with {f} for the files' folder, words the one line must hold).
USER_ERRORS = [
    ("unknown run", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--run", "999"],
     ["store.sqlite", "no run", "999"]),
    ("--db in a missing folder", ["acquire", "--device", NOWHERE, "--db", "{f}/missing/x.sqlite", "--run", "1"],
     ["missing/x.sqlite", "does not exist"]),
    ("--db is a folder", ["acquire", "--device", NOWHERE, "--db", "{f}/a-folder", "--run", "1"],
     ["a-folder", "is a folder"]),
    ("serve --db in a missing folder", ["serve", "--db", "{f}/missing/x.sqlite"], ["missing", "does not exist"]),
    ("acquire -o in a missing folder", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--plan",
                                        "{f}/plan.json", "-o", "{f}/missing/t.binary"], ["missing/t.binary"]),
    ("plan -o in a missing folder", ["plan", "--rate", "0.01", "-o", "{f}/missing/p.json"], ["missing/p.json"]),
    ("trial -o in a missing folder", ["trial", "--builtin", "fabric", "--rate", "0.05", "-o", "{f}/missing/x.binary"],
     ["missing/x.binary", "does not exist"]),
    ("render -o is a folder", ["render", "{f}/short.binary", "-o", "{f}/a-folder"], ["a-folder", "is a folder"]),
    ("demo --out is a file", ["demo", "--out", "{f}/a-file"], ["a-file", "is not a folder"]),
    ("truncated plan", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--plan", "{f}/truncated.json"],
     ["truncated.json", "not valid JSON"]),
    ("plan not JSON", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--plan", "{f}/not-json.json"],
     ["not-json.json", "not valid JSON"]),
    ("plan of another format", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--plan",
                                "{f}/wrong-format.json"], ["wrong-format.json", "format"]),
    ("missing plan", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--plan", "{f}/none.json"],
     ["none.json", "cannot be read"]),
    ("neither plan nor run", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite"], ["--plan", "--run"]),
    ("rig file missing a key", ["rig", "--rig", "{f}/rig.toml"], ["rig.toml", "settle_time"]),
    ("rig file not TOML", ["plan", "--rate", "0.01", "--rig", "{f}/rig-syntax.toml", "-o", "{f}/p.json"],
     ["rig-syntax.toml"]),
    ("missing rig file", ["sim", "--material", "fabric", "--listen", "socket://127.0.0.1:0", "--rig", "{f}/no.toml"],
     ["no.toml"]),
    ("truncated table", ["eval", "{f}/short.binary", "{f}/short.binary"], ["short.binary", "too short"]),
    ("table shorter than its header", ["trial", "{f}/tiny.binary", "--rate", "0.05"], ["tiny.binary", "too short"]),
    ("simulator on a truncated table", ["sim", "--material", "{f}/short.binary", "--listen", "socket://127.0.0.1:0"],
     ["short.binary", "too short"]),
    ("missing table", ["render", "{f}/none.binary", "-o", "{f}/x.png"], ["none.binary", "no such file"]),
    ("unknown material", ["sim", "--material", "no-such", "--listen", "socket://127.0.0.1:0"],
     ["no-such", "unknown material"]),
    ("demo on a missing table", ["demo", "--material", "{f}/none.binary", "--out", "{f}/demo"], ["none.binary"]),
    ("demo --drift out of range", ["demo", "--drift", "5", "--out", "{f}/demo"], ["drift 5.0", "[-1, 1]"]),
    ("bad --listen", ["sim", "--material", "fabric", "--listen", "bogus"], ["bogus", "socket://HOST:PORT"]),
    ("bad --rate", ["plan", "--rate", "abc", "-o", "{f}/p.json"], ["--rate", "(0, 1]"]),
    ("bad --block", ["plan", "--rate", "0.01", "--block", "0x1x1", "-o", "{f}/p.json"], ["--block"]),
    ("bad --run", ["acquire", "--device", NOWHERE, "--db", "{f}/store.sqlite", "--run", "0"], ["--run", ">= 1"]),
    ("bad --port", ["serve", "--db", "{f}/store.sqlite", "--port", "70000"], ["--port", "0..65535"]),
    ("bad --corrupt-rate", ["sim", "--material", "fabric", "--pty", "--corrupt-rate", "2"], ["--corrupt-rate"]),
    ("--stall-after without --stall-axis", ["sim", "--material", "fabric", "--pty", "--stall-after", "3"],
     ["--stall-axis"]),
    ("missing required option", ["acquire", "--db", "{f}/store.sqlite", "--run", "1"], ["--device"]),
    ("unknown command", ["frobnicate"], ["frobnicate", "COMMAND"]),
]


@pytest.mark.parametrize(("args", "words"), [case[1:] for case in USER_ERRORS], ids=[c[0] for c in USER_ERRORS])
def test_a_user_error_is_one_line_and_status_2(files, args, words):
    result = run_gonio(*(a.format(f=files) for a in args), timeout=120)
    assert_one_line_error(result, *(w.format(f=files) for w in words))


def test_an_unreachable_device_fails_the_run_in_one_line(files, tmp_path):
    result = run_gonio("acquire", "--device", NOWHERE, "--db", tmp_path / "store.sqlite", "--plan",
                       files / "plan.json", timeout=120)
    assert_one_line_error(result, "run 1 ended failed", "127.0.0.1:1", stdout=None)
    assert result.stdout.startswith("run 1: failed, 0 of ")  # what happened, on stdout
