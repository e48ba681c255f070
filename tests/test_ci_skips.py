"""Under CI no test may skip: the rule in conftest.py, checked on a small inner test session."""

from __future__ import annotations

from pathlib import Path

pytest_plugins = ["pytester"]

CONFTEST = Path(__file__).with_name("conftest.py")


def _session(pytester, monkeypatch, ci):
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makeini("[pytest]\nmarkers =\n    tables: needs tables\n")
    pytester.makepyfile(test_inner="""
        import pytest

        def test_skips():
            pytest.skip("no browser here")

        def test_needs_tables(merl_dir):
            pass

        def test_passes():
            pass
    """)
    monkeypatch.delenv("GONIO_MERL_DIR", raising=False)
    blocker = pytester.path / "not-a-folder"  # a cache "folder" that is a file: no table can be written
    blocker.write_text("")
    monkeypatch.setenv("GONIO_CACHE_DIR", str(blocker))
    if ci:
        monkeypatch.setenv("CI", "true")
    else:
        monkeypatch.delenv("CI", raising=False)
    return pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")


def test_outside_ci_an_unwritable_table_cache_or_a_missing_browser_skips(pytester, monkeypatch):
    result = _session(pytester, monkeypatch, ci=False)
    result.assert_outcomes(passed=1, skipped=2)


def test_under_ci_every_skip_fails_with_its_reason(pytester, monkeypatch):
    result = _session(pytester, monkeypatch, ci=True)
    result.assert_outcomes(passed=1, failed=1, errors=1)
    result.stdout.fnmatch_lines(["*skipped under CI, where no test may skip*no browser here*",
                                 "*skipped under CI, where no test may skip*table cache cannot be written*"])
