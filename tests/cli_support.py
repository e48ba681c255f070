"""Helpers of the ``gonio`` command's tests: run it as a user does, read its JSON, check its errors."""

from __future__ import annotations

import json
import subprocess

from gonio.self_command import gonio_command


def run_gonio(*args, cwd=None, timeout=300):
    """``gonio ARGS`` in a subprocess (:func:`gonio.self_command.gonio_command`); the CompletedProcess (text)."""
    return subprocess.run(gonio_command(*args), capture_output=True, text=True, cwd=cwd, timeout=timeout)


def strict_json(text):
    """Parse JSON refusing NaN / Infinity (not JSON, although Python writes them by default)."""
    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")
    return json.loads(text, parse_constant=refuse)


def assert_one_line_error(result, *words, stdout=""):
    """Status 2, no traceback, stderr one line ``gonio: error: ...`` containing ``words``; stdout as given."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("gonio: error: ")
    for word in words:
        assert word in lines[0]
    if stdout is not None:
        assert result.stdout == stdout
