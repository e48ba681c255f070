"""The bad-input corpus of ``tests/data/bad_inputs``: build its cases and walk them through ``gonio``.

A case is a command line that must fail as a user mistake: status 2, one
stderr line ``gonio: error: ...``, no traceback, within a timeout.
:func:`build_corpus` turns the corpus folder into cases (the bad files are
written or linked into a scratch folder, the placeholders of ``cases.txt``
filled in); :func:`walk` runs them in a few worker processes, each running
its share in-process through :func:`gonio.cli.main` (stderr captured,
``SystemExit`` caught, a ``SIGALRM`` per case against hangs, an address-space
limit against runaway memory); :func:`run_subprocess` runs one case as a
user does, ``python -P -m gonio ...``.

Run as a script it walks the whole corpus and prints the counts::

    PYTHONPATH=. python -P tests/bad_inputs_support.py [--all]

(``--all`` prints every case's error line, to read the messages.)
"""

from __future__ import annotations

import io
import json
import os
import shlex
import struct
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

DATA = Path(__file__).resolve().parent / "data" / "bad_inputs"
#: Seconds a case may take in-process before it counts as a hang.
CASE_TIMEOUT = 60
#: Address space of a worker: a case that would use more fails (MemoryError) rather than take the machine.
WORKER_MEMORY = 6 * 2 ** 30
MERL_BYTES = 12 + 90 * 90 * 180 * 3 * 8


@dataclass
class Case:
    name: str
    argv: list


@dataclass
class Outcome:
    name: str
    argv: list
    status: object
    stderr: str
    hung: bool = False
    traceback: str = ""

    def problems(self):
        """What is wrong with this outcome ([] when it is a clean one-line user error)."""
        found = []
        lines = self.stderr.strip().splitlines()
        if self.hung:
            found.append("hang")
        if self.traceback or "Traceback" in self.stderr:
            found.append("traceback")
        if len(lines) > 1:
            found.append("multi-line")
        if not self.hung and self.status != 2:
            found.append(f"status {self.status}")
        if len(lines) == 0 or not lines[0].startswith("gonio: error: "):
            found.append("no 'gonio: error:' line")
        return found


# --------------------------------------------------------------------------- building the corpus


def _edits(path):
    """``(key path, raw value or None for delete)`` of each line of an edits file."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        key, _, value = line.partition(" ")
        if value == "-":
            yield key, None
        elif value.startswith("="):
            yield key, str(eval(value[1:], {"__builtins__": {"str": str, "range": range}}))
        else:
            yield key, value


def _put(data, dotted, value):
    *parents, last = dotted.split(".")
    for part in parents:
        data = data[int(part)] if isinstance(data, list) else data[part]
    if isinstance(data, list):
        last = int(last)
        if value is None:
            del data[last]
        else:
            data[last] = value
    elif value is None:
        del data[last]
    else:
        data[last] = value


_MARK = "@@RAW@@"


def _edited_plan(base, key, raw):
    data = json.loads(json.dumps(base))
    _put(data, key, None if raw is None else _MARK)
    return json.dumps(data, indent=1).replace(f'"{_MARK}"', raw or "")


def _toml_value(value):
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _toml(data, prefix=""):
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{prefix}{k}]", _toml(v, f"{prefix}{k}.")]
    return "\n".join(lines)


def _edited_rig(base, key, raw):
    data = json.loads(json.dumps(base))
    _put(data, key, None if raw is None else _MARK)
    return _toml(data).replace(f'"{_MARK}"', raw or "") + "\n"


def _safe(text):
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)[:60]


def _merl(path, values, header=(90, 90, 180), size=None):
    """A MERL-size table of ``values`` (a float) at ``path``, or its first ``size`` bytes."""
    with open(path, "wb") as f:
        f.write(struct.pack("<3i", *header))
        chunk = struct.pack("<d", values) * (2 ** 17)
        left = (MERL_BYTES if size is None else size) - 12
        while left > 0:
            piece = chunk[:left]
            f.write(piece)
            left -= len(piece)


def special_paths(root):
    """The paths that are not ordinary files: ``{placeholder: path}``."""
    root.mkdir(parents=True, exist_ok=True)
    paths = {"fifo": root / "a-fifo", "dir": root / "a-folder", "loop": root / "a-loop",
             "dangling": root / "a-dangling-link", "missing": root / "no-such-file", "devnull": Path("/dev/null")}
    if not paths["fifo"].exists():
        os.mkfifo(paths["fifo"])
    paths["dir"].mkdir(exist_ok=True)
    if not paths["loop"].is_symlink():
        os.symlink(paths["loop"], paths["loop"])
    if not paths["dangling"].is_symlink():
        os.symlink(root / "nowhere", paths["dangling"])
    return paths


def _files(work, folder, edits, name, base, edited):
    """The bad files of ``folder`` and those the lines of ``edits`` make from ``base`` (written into ``work``)."""
    paths = sorted(str(p) for p in (DATA / folder).iterdir())
    for i, (key, raw) in enumerate(_edits(DATA / edits)):
        path = work / name.format(f"{i:03d}-{_safe(key)}")
        path.write_text(edited(base, key, raw), encoding="utf-8")
        paths.append(str(path))
    return paths


def build_corpus(root):
    """Every case of the corpus, its files written under ``root``; a list of :class:`Case`."""
    root = Path(root)
    specials = special_paths(root / "special")
    fixed = {name: str(p) for name, p in specials.items()}
    work = root / "files"
    work.mkdir(parents=True, exist_ok=True)
    fixed["plan"] = str(DATA / "base_plan.json")
    fixed["rig"] = str(DATA / "base_rig.toml")
    fixed["notsqlite"] = str(DATA / "cases.txt")
    fixed["emptyfile"] = str(DATA / "tables" / "empty.binary")

    plans = _files(work, "plans", "plan_edits.txt", "plan-{}.json",
                   json.loads((DATA / "base_plan.json").read_text(encoding="utf-8")), _edited_plan)
    rigs = _files(work, "rigs", "rig_edits.txt", "rig-{}.toml",
                  tomllib.loads((DATA / "base_rig.toml").read_text(encoding="utf-8")), _edited_rig)
    huge_rig = work / "rig-huge.toml"
    huge_rig.write_text((DATA / "base_rig.toml").read_text() + ("# padding\n" * 300_000))
    rigs.append(str(huge_rig))

    tables = sorted(str(p) for p in (DATA / "tables").iterdir())
    generated = {"neg_table": work / "all-negative.binary", "nan_table": work / "nan.binary",
                 "truncated_table": work / "truncated.binary", "long_table": work / "too-long.binary",
                 "zero_header_table": work / "zero-header.binary"}
    _merl(generated["neg_table"], -1.0)
    _merl(generated["nan_table"], float("nan"))
    _merl(generated["truncated_table"], 0.5, size=MERL_BYTES // 2)
    _merl(generated["long_table"], 0.5, size=MERL_BYTES + 8)
    _merl(generated["zero_header_table"], 0.5, header=(0, 0, 0))
    tables += [str(p) for p in generated.values()]
    fixed.update({k: str(v) for k, v in generated.items()})
    link = work / "link-to-bad-plan.json"
    if not link.is_symlink():
        os.symlink(DATA / "plans" / "binary_garbage.json", link)
    plans.append(str(link))
    odd = [str(specials[k]) for k in ("fifo", "dir", "loop", "dangling", "missing", "devnull")]
    each = {"each_plan": plans + odd, "each_rig": rigs + odd,
            "each_table": tables + odd + [str(DATA / "base_plan.json")]}

    cases = []
    counter = iter(range(10 ** 6))
    for n, line in enumerate((DATA / "cases.txt").read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        kinds = [k for k in each if "{" + k + "}" in line]
        values = each[kinds[0]] if kinds else [None]
        for value in values:
            filled = line
            if kinds:
                filled = filled.replace("{" + kinds[0] + "}", shlex.quote(value))
            while "{out}" in filled:
                filled = filled.replace("{out}", str(root / "out" / f"o{next(counter)}"), 1)
            for key, path in fixed.items():
                filled = filled.replace("{" + key + "}", shlex.quote(path))
            filled = filled.replace("{nothing}", "")
            argv = shlex.split(filled)
            label = f"cases.txt:{n}" + (f" {Path(value).name}" if kinds else "")
            cases.append(Case(label, argv))
    (root / "out").mkdir(exist_ok=True)
    return cases


# --------------------------------------------------------------------------- running cases


class _Hang(BaseException):
    pass


def _run_in_process(case):
    import signal
    import traceback

    from gonio.cli import main

    def alarm(signum, frame):
        raise _Hang()

    old_out, old_err = sys.stdout, sys.stderr
    out, err = io.StringIO(), io.StringIO()
    signal.signal(signal.SIGALRM, alarm)
    signal.alarm(CASE_TIMEOUT)
    status, tb, hung = None, "", False
    try:
        sys.stdout, sys.stderr = out, err
        status = main(case["argv"])
    except SystemExit as exc:
        status = exc.code
    except _Hang:
        hung = True
    except BaseException:
        tb = traceback.format_exc()
    finally:
        signal.alarm(0)
        sys.stdout, sys.stderr = old_out, old_err
    return {"name": case["name"], "argv": case["argv"], "status": status, "stderr": err.getvalue(),
            "hung": hung, "traceback": tb}


def _worker(cases_file, results_file):
    """Run the cases of ``cases_file`` (JSON) in this process, one result line each into ``results_file``."""
    import resource

    import gonio.cli  # noqa: F401 - imported before the memory limit

    resource.setrlimit(resource.RLIMIT_AS, (WORKER_MEMORY, WORKER_MEMORY))
    cases = json.loads(Path(cases_file).read_text())
    with open(results_file, "a", encoding="utf-8") as results:
        for case in cases:
            results.write(json.dumps(_run_in_process(case)) + "\n")
            results.flush()
    os._exit(0)  # threads a failed case left behind must not keep the worker alive


def walk(cases, workers=3, cwd=None):
    """Every case run in-process in ``workers`` worker processes; a list of :class:`Outcome`."""
    scratch = Path(tempfile.mkdtemp(prefix="gonio-bad-inputs-"))
    shares = [cases[i::workers] for i in range(workers)]
    procs = []
    for i, share in enumerate(shares):
        (scratch / f"cases{i}.json").write_text(json.dumps([c.__dict__ for c in share]))
        procs.append(subprocess.Popen(
            [sys.executable, "-P", __file__, "--worker", str(scratch / f"cases{i}.json"), str(scratch / f"out{i}")],
            cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    outcomes = []
    for i, (proc, share) in enumerate(zip(procs, shares)):
        try:
            proc.wait(timeout=CASE_TIMEOUT * len(share) + 60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        path = scratch / f"out{i}"
        done = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
        outcomes += [Outcome(**d) for d in done]
        for case in share[len(done):len(done) + 1]:  # the case the worker died on
            outcomes.append(Outcome(case.name, case.argv, None, "", traceback=f"worker died ({proc.returncode})"))
        for case in share[len(done) + 1:]:
            outcomes += [_outcome_of_subprocess(case, cwd)]
    return outcomes


def run_subprocess(argv, cwd=None, timeout=CASE_TIMEOUT * 2):
    """``python -P -m gonio ARGV`` as a user runs it: ``(status or None on a hang, stderr)``."""
    try:
        done = subprocess.run([sys.executable, "-P", "-m", "gonio", *argv], capture_output=True, text=True,
                              stdin=subprocess.DEVNULL, timeout=timeout, cwd=cwd, errors="replace")
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        return None, err
    return done.returncode, done.stderr


def _outcome_of_subprocess(case, cwd=None):
    status, stderr = run_subprocess(case.argv, cwd)
    return Outcome(case.name, case.argv, status, stderr, hung=status is None)


def summary(outcomes):
    """Counts of each problem over ``outcomes``: ``{"cases": n, "hang": h, "traceback": t, "multi-line": m, ...}``."""
    counts = {"cases": len(outcomes), "traceback": 0, "hang": 0, "multi-line": 0, "other": 0}
    for outcome in outcomes:
        found = outcome.problems()
        for problem in found:
            key = problem if problem in counts else "other"
            counts[key] += 1
    return counts


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        _worker(sys.argv[2], sys.argv[3])
    with tempfile.TemporaryDirectory() as folder:
        everything = build_corpus(folder)
        results = walk(everything, cwd=folder)
        print(json.dumps(summary(results)))
        for result in results:
            if "--all" in sys.argv:
                print(f"{result.name}: {result.stderr.strip()[:300]}")
            elif result.problems():
                first = (result.traceback.strip().splitlines() or result.stderr.strip().splitlines() or [""])[-1]
                print(f"{result.name}: {', '.join(result.problems())}: {shlex.join(result.argv)[:150]}\n"
                      f"    {first[:300]}")
