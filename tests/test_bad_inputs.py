"""Every bad input of the corpus (tests/data/bad_inputs) ends as one ``gonio: error:`` line and status 2.

The corpus is data: a bad plan is a file in ``plans/`` or a line of
``plan_edits.txt``, a bad rig file one in ``rigs/`` or a line of
``rig_edits.txt``, a bad table one in ``tables/`` (tiny ones; the MERL-size
ones are generated here), a bad command line a line of ``cases.txt`` (whose
``{each_plan}``, ``{each_rig}``, ``{each_table}`` lines run every bad file
through every command that reads it).  Adding a case is adding a file or a
line.  :mod:`bad_inputs_support` builds and walks it: in-process in a few
workers for speed, and a sample (every FIFO case among them) as real
``python -P -m gonio`` processes, where a hang or a traceback shows as a
user sees it.  The library checks behind the messages are tested directly
at the end.
"""

from __future__ import annotations

import os
import shlex
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest
from bad_inputs_support import DATA, Outcome, build_corpus, run_subprocess, summary, walk

#: The issue's probe had 261 bad-input cases; the corpus keeps at least as many.
MIN_CASES = 261
#: Every how-many-th case also runs as a real process (and every FIFO case does).
SAMPLE_EVERY = 40


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad-inputs")
    return root, build_corpus(root)


def _report(outcomes):
    bad = [o for o in outcomes if o.problems()]
    lines = [f"{o.name}: {', '.join(o.problems())}: {shlex.join(o.argv)[:200]}\n    "
             f"{(o.traceback.strip().splitlines() or o.stderr.strip().splitlines() or [''])[-1][:300]}"
             for o in bad[:30]]
    return f"{summary(outcomes)}\n" + "\n".join(lines)


def test_the_corpus_is_at_least_the_issues_size(corpus):
    _, cases = corpus
    assert len(cases) >= MIN_CASES
    commands = {case.argv[0] for case in cases if case.argv}
    assert {"acquire", "plan", "rig", "sim", "trial", "eval", "render", "demo", "serve", "bench"} <= commands


def test_every_bad_input_is_one_line_and_status_2(corpus):
    root, cases = corpus
    outcomes = walk(cases, workers=3, cwd=root)
    assert len(outcomes) == len(cases)
    assert not any(o.problems() for o in outcomes), _report(outcomes)


def test_a_sample_as_real_processes(corpus):
    """No traceback, no hang, one line, status 2, as ``python -P -m gonio`` (FIFOs always among them)."""
    root, cases = corpus
    sample = [c for i, c in enumerate(cases) if i % SAMPLE_EVERY == 0 or any("fifo" in a for a in c.argv)]
    assert len(sample) >= 20

    def run(case):
        status, stderr = run_subprocess(case.argv, cwd=root)
        return Outcome(case.name, case.argv, status, stderr, hung=status is None)

    with ThreadPoolExecutor(3) as pool:
        outcomes = list(pool.map(run, sample))
    assert not any(o.problems() for o in outcomes), _report(outcomes)


# --------------------------------------------------------------------------- a reference checked up front


def test_a_bad_reference_fails_before_anything_is_measured(tmp_path):
    """``acquire --reference BAD`` against a live simulator: refused at once, no run created, nothing measured."""
    from gonio.acquisition.store import Store
    from gonio.sim.launch import simulator

    bad = tmp_path / "truncated.binary"
    bad.write_bytes((DATA / "tables" / "header_and_a_bit.binary").read_bytes())
    db = tmp_path / "store.sqlite"
    with simulator("glossy-plastic", "--speed", "0") as (_, url):
        status, stderr = run_subprocess(["acquire", "--device", url, "--db", str(db), "--plan",
                                         str(DATA / "base_plan.json"), "--reference", str(bad)], cwd=tmp_path)
    assert Outcome("reference", [], status, stderr).problems() == [], stderr
    assert "reference" in stderr and "file too short" in stderr
    assert not db.exists() or Store(db).list_runs() == []


# --------------------------------------------------------------------------- the library checks behind the messages


def test_read_text_refuses_a_fifo_without_blocking(tmp_path):
    from gonio.files import read_text

    fifo = tmp_path / "plan.json"
    os.mkfifo(fifo)
    done = []

    def read():
        try:
            read_text(fifo, ValueError)
        except ValueError as error:
            done.append(str(error))
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(5)
    assert done and "not a regular file" in done[0]


def test_read_text_bounds_the_size_and_drops_a_bom(tmp_path):
    from gonio.files import read_text

    path = tmp_path / "a.toml"
    path.write_bytes(b"\xef\xbb\xbfname = 1\n")
    assert read_text(path, ValueError) == "name = 1\n"
    with pytest.raises(ValueError, match="too big"):
        read_text(path, ValueError, max_bytes=4)
    with pytest.raises(ValueError, match="home folder"):
        read_text("~nosuchuser-gonio/x.json", ValueError)


def test_a_rig_grid_that_would_not_fit_is_refused_with_its_figure():
    from gonio.devices.rig_file import MAX_PHI_H_CANDIDATES, RigConfigError, rig_as_dict, rig_fields
    from gonio.devices.rig_model import RigModel

    data = rig_as_dict(RigModel.default())
    data["azimuth_step"] = 0.00005
    with pytest.raises(RigConfigError, match="7,200,000 phi_h candidates") as info:
        rig_fields(data)
    assert f"at most {MAX_PHI_H_CANDIDATES:,}" in str(info.value)
    data["azimuth_step"] = 360 / MAX_PHI_H_CANDIDATES  # the finest accepted
    rig_fields(data)
    data["settle_time"] = 10 ** 400
    with pytest.raises(RigConfigError, match="integer of 401 digits"):
        rig_fields(data)


def test_plan_bounds():
    import json

    from gonio.acquisition.plan_file import MAX_REPEATS, PlanError, parse_json

    base = json.loads((DATA / "base_plan.json").read_text())
    parse_json(json.dumps(base))
    first = base["entries"][0]
    repeated = dict(base, entries=[dict(first, entry=i) for i in range(MAX_REPEATS)])
    parse_json(json.dumps(repeated))  # a cell re-measured up to MAX_REPEATS times is fine
    repeated["entries"].append(dict(first, entry=MAX_REPEATS))
    with pytest.raises(PlanError, match=f"more than {MAX_REPEATS} times"):
        parse_json(json.dumps(repeated))
    with pytest.raises(PlanError, match="no entries"):
        parse_json(json.dumps(dict(base, entries=[])))
    with pytest.raises(PlanError, match="block"):
        parse_json(json.dumps(dict(base, block=[2 ** 70, 10, 10])))
    with pytest.raises(PlanError, match="nested too deeply"):
        parse_json("[" * 100_000 + "]" * 100_000)


def test_blocks_are_bounded_by_the_grid():
    from gonio.reconstruction.sampling import parse_block

    assert parse_block("90x90x180") == (90, 90, 180)
    for bad in ("91x10x10", "10x10x181", f"{2 ** 70}x10x10", "10x10x" + "9" * 5000):
        with pytest.raises(ValueError, match="10x10x10"):
            parse_block(bad)
