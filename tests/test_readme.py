"""Every figure in the README's results sections is one its results file holds.

The README marks what a bench or a command produced with
``<!-- NAME -->`` ... ``<!-- /NAME -->``; :data:`SOURCES` says where each
section's figures come from (``benchmarks/results/*.md`` and ``.json``, or
the output of a ``gonio`` command run here).  For each section:

- every Markdown table matches a table of its results ``.md``: the same
  rows (by their first cell), and each README row's cells appear in that
  row, in order (a README table may leave columns out);
- every number of the prose (outside tables, code and inline code) is a
  number of a source: one its ``.md`` prints, or a value of its ``.json``
  (or of a command's JSON) rounded to the README's decimals;
- the ``gonio rig`` output shown in ``rig-report`` is what ``gonio rig``
  prints.

A section nested in another (``generalisation`` in ``results``) is checked
against its own sources only.  When a bench is run again, the section is
rewritten from its new results and this test keeps passing; a figure typed
by hand, or left over from an older run, fails it.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import tempfile
from decimal import Decimal
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"

#: Commands whose output is a source: name -> argv after ``gonio``.
COMMANDS = {"gonio rig": ("rig",), "gonio rig --json": ("rig", "--json"),
            "gonio plan --rate 0.05": ("plan", "--rate", "0.05", "-o", "SCRATCH/plan.json", "--json")}

#: section -> its sources: results file stems (``.md`` and ``.json``) and commands of :data:`COMMANDS`.
SOURCES = {
    "results": ("paper_table", "paper_blocks"),
    "generalisation": ("generalisation",),
    "rig-report": ("gonio rig", "gonio rig --json", "gonio plan --rate 0.05"),
    "rig-bench": ("rig",),
    "service-bench": ("service", "service_before", "service_previous"),
    "sim-quality": ("sim_quality", "sim_quality_before", "sim_quality_previous", "gonio rig", "gonio rig --json"),
    "prior-bench": ("prior", "prior_test_dbs", "prior_reduced", "prior_tiny", "prior_speed", "prior_previous",
                    "prior_speed_previous"),
    "bluesky-bench": ("bluesky",),
}

MARKER = re.compile(r"<!-- (/?)([\w-]+) -->")
#: A number: digits with optional thousands commas and decimals, not inside a word or a version.
NUMBER = re.compile(r"(?<![\w.])\d{1,3}(?:,\d{3})+(?:\.\d+)?(?!\d)|(?<![\w.,])\d+(?:\.\d+)?(?![\d.]\d)")
#: Words that hold digits but are not figures: commit hashes, x86_64 and the like.
NOT_FIGURES = re.compile(r"\b(?=\w*\d)(?=\w*[a-z_])\w+\b")


def sections(text):
    """``{name: text}`` of the marked sections; a nested section's text is left out of its parent's."""
    found, stack = {}, []
    for match in MARKER.finditer(text):
        closing, name = match.groups()
        if not closing:
            stack.append((name, match.end(), []))
            continue
        assert stack and stack[-1][0] == name, f"README: <!-- /{name} --> closes nothing open"
        _, start, holes = stack.pop()
        body, cursor = [], start
        for hole_start, hole_end in holes:
            body.append(text[cursor:hole_start])
            cursor = hole_end
        body.append(text[cursor:match.start()])
        found[name] = "".join(body)
        if stack:
            stack[-1][2].append((start - len(f"<!-- {name} -->"), match.end()))
    assert not stack, f"README: <!-- {stack[-1][0]} --> is never closed"
    return found


@cache
def readme_sections():
    return sections(README.read_text(encoding="utf-8"))


@cache
def command_output(name):
    with tempfile.TemporaryDirectory() as scratch:  # where ``gonio plan`` writes its plan
        argv = [arg.replace("SCRATCH", scratch) for arg in COMMANDS[name]]
        result = subprocess.run([sys.executable, "-P", "-m", "gonio", *argv], capture_output=True, text=True,
                                timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    return result.stdout


def source_texts(name):
    """``(markdown texts, json documents)`` of a section's sources."""
    texts, documents = [], []
    for source in SOURCES[name]:
        if source in COMMANDS:
            out = command_output(source)
            if "--json" in COMMANDS[source]:
                documents.append(json.loads(out))
            else:
                texts.append(out)
            continue
        texts.append((RESULTS / f"{source}.md").read_text(encoding="utf-8"))
        path = RESULTS / f"{source}.json"
        if path.is_file():
            documents.append(json.loads(path.read_text(encoding="utf-8")))
    return texts, documents


def numbers(text):
    """The numbers of ``text`` as printed (commas dropped, signs ignored)."""
    return [m.group().replace(",", "") for m in NUMBER.finditer(NOT_FIGURES.sub(" ", text))]


def leaves(document):
    """Every number of a JSON document (numeric strings included, e.g. "1.80 1.50 1.36")."""
    if isinstance(document, bool):
        return
    if isinstance(document, (int, float)):
        if math.isfinite(document):
            yield abs(document)
    elif isinstance(document, str):
        for found in numbers(document):
            yield float(found)
    elif isinstance(document, dict):
        for value in document.values():
            yield from leaves(value)
    elif isinstance(document, list):
        for value in document:
            yield from leaves(value)


def known(printed, values, figure):
    """Is ``figure`` (a number as the README prints it) printed in a source, or a value rounded so?"""
    exact = Decimal(figure)
    if exact in printed:
        return True
    decimals = -exact.as_tuple().exponent
    return any(round(value, decimals) == float(exact) for value in values)


def table_rows(text):
    """Markdown tables of ``text``: lists of rows (cells stripped of ``**``), the header row first."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        line = line.strip()
        if line.startswith("|"):
            cells = [cell.strip().replace("**", "") for cell in line.strip("|").split("|")]
            if not all(re.fullmatch(r":?-+:?", cell) for cell in cells if cell):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def is_subsequence(part, whole):
    cells = iter(whole)
    return all(any(cell == other for other in cells) for cell in part)


def prose(text):
    """``text`` without its tables, code blocks (fenced or indented) and inline code."""
    text = re.sub(r"```.*?```", " ", text, flags=re.S)
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("|") and not line.startswith("    ")]
    return re.sub(r"`[^`]*`", " ", "\n".join(lines))


def test_the_readme_has_every_results_section():
    assert set(readme_sections()) >= set(SOURCES), sorted(set(SOURCES) - set(readme_sections()))


@pytest.mark.parametrize("name", SOURCES)
def test_every_table_of_a_section_is_a_table_of_its_results(name):
    texts, _ = source_texts(name)
    theirs = [table for text in texts for table in table_rows(text)]
    for table in table_rows(readme_sections()[name]):
        rows = table[1:]
        keys = [row[0] for row in rows]
        match = [t for t in theirs if [row[0] for row in t[1:]] == keys]
        assert match, f"README {name}: no results table has the rows {keys}"
        assert any(all(is_subsequence(mine, other) for mine, other in zip(rows, t[1:])) for t in match), \
            f"README {name}: a row of the table {keys} differs from its results: {rows}"


@pytest.mark.parametrize("name", SOURCES)
def test_every_figure_of_a_sections_prose_is_in_its_results(name):
    texts, documents = source_texts(name)
    printed = {Decimal(n) for text in texts for n in numbers(text)}
    values = [v for document in documents for v in leaves(document)]
    unknown = [n for n in numbers(prose(readme_sections()[name])) if not known(printed, values, n)]
    assert not unknown, f"README {name}: figures no source holds: {unknown}"


def test_the_rig_report_is_what_gonio_rig_prints():
    block = [line[4:] for line in readme_sections()["rig-report"].splitlines() if line.startswith("    ")]
    assert block[0] == "$ gonio rig"
    assert "\n".join(block[1:]) == command_output("gonio rig").rstrip("\n")
