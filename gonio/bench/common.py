"""What the benchmarks share: tables, the machine header, progress and result files.

Results are written as a pair ``NAME.json`` (every trial, machine readable,
``inf`` as ``null``) and ``NAME.md`` (the report), both replaced atomically
after every trial, so that an interrupted benchmark still leaves a valid,
partial report and ``--resume`` can pick up where it stopped.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

from tqdm import tqdm

from ..errors import GonioError
from ..files import write_atomic
from ..jsonable import jsonable
from ..reconstruction import measured
from ..reconstruction.merl import read_merl

#: The seed paper's six materials, in the order of its table.
SEED_MATERIALS = (
    "dark-red-paint",
    "green-fabric",
    "blue-metallic-paint",
    "gold-paint",
    "fruitwood-241",
    "chrome-steel",
)

#: The sampling rates of the protocol (EVALUATION.md).
PROTOCOL_RATES = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5)

#: The shipped databases of measured materials (:mod:`gonio.reconstruction.measured`).
DATABASES = measured.DATABASES

#: Where results go, relative to the current directory.
DEFAULT_OUT = Path("benchmarks") / "results"

#: Environment variable naming a folder of the seed materials' tables used instead of the cache.
MERL_DIR_VAR = measured.MERL_DIR_VAR


class BenchError(GonioError, ValueError):
    """A benchmark cannot run as asked (missing table, unknown material...)."""


# --------------------------------------------------------------------------- tables


def cache_root() -> Path:
    """The cache of the shipped materials' tables, one folder per database: ``cache_dir()/tables``."""
    return measured.cache_dir() / "tables"


def default_merl_dir() -> Path:
    """Folder of the seed materials' tables: ``$GONIO_MERL_DIR``, else the cache's ``merl`` folder."""
    value = os.environ.get(MERL_DIR_VAR)
    return Path(value).expanduser() if value else cache_root() / "merl"


def _repository_root() -> Path:
    # gonio/bench/common.py -> the checkout holding the gonio package.
    return Path(__file__).resolve().parents[2]


def list_materials(db) -> list[str]:
    """Names of every shipped material of a database, in its order."""
    if db not in DATABASES:
        raise BenchError(f"database {db!r} is unknown; choose from {', '.join(DATABASES)}")
    return measured.names(db)


def table_path(name, folder=None, db="merl") -> Path:
    """``folder/<name>.binary``, written there from the shipped material first if missing.

    With no ``folder``, the material's file in the cache
    (:func:`gonio.reconstruction.measured.table_path`, where a damaged file
    is written again).  A file already in another folder is used as it is,
    whatever made it.
    """
    try:
        if folder is None:
            return measured.table_path(db, name)
        folder = Path(folder).expanduser()
        if folder == cache_root() / db:
            return measured.table_path(db, name, cache=cache_root())
        path = folder / f"{name}.binary"
        if not path.is_file():
            measured.write_table(path, db, name)
        return path
    except measured.MeasuredError as error:
        raise BenchError(f"{name}: {error}") from None


def load_table(name, folder=None, db="merl"):
    """The table of a material (see :func:`table_path`), read by ``read_merl``."""
    return read_merl(table_path(name, folder, db=db))


# --------------------------------------------------------------------------- machine header


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_gb():
    try:
        with open("/proc/meminfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 1024**2, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _commit():
    try:
        result = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=_repository_root(),
                                capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return (result.stdout.strip() or None) if result.returncode == 0 else None


def machine_header(command, **extra) -> dict:
    """Who ran what, where and when: goes at the top of every result file."""
    import numpy
    import scipy

    from .. import __version__

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    header = {
        "command": command,
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "memory_gb": _memory_gb(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "gonio": __version__,
        "commit": _commit(),
    }
    header.update(extra)
    return header


def header_markdown(header, runs=()) -> str:
    """The header as Markdown lines; earlier runs a resumed result builds on are listed too."""
    lines = [
        f"Command: `{header['command']}`",
        "",
        f"- date: {header['date']}",
        f"- machine: {header['platform']}; {header['cpu']}; {header['cores']} cores "
        f"({header['usable_cores']} usable); {header['memory_gb']} GB RAM",
        f"- software: Python {header['python']}, numpy {header['numpy']}, scipy {header['scipy']}, "
        f"gonio {header['gonio']}" + (f" (commit {header['commit']})" if header.get("commit") else ""),
    ]
    for key, value in header.items():
        if key not in {"command", "date", "platform", "cpu", "cores", "usable_cores", "memory_gb",
                       "python", "numpy", "scipy", "gonio", "commit"}:
            lines.append(f"- {key.replace('_', ' ')}: {value}")
    earlier = [run for run in runs if run is not header]
    if earlier:
        lines.append("- resumed; earlier runs contributed trials: " + "; ".join(
            f"{run['date']} on {run['cpu']} (`{run['command']}`)" for run in earlier))
    return "\n".join(lines)


# --------------------------------------------------------------------------- numbers


#: Metrics stored as ``null`` in JSON when infinite (a perfect render).
PSNR_KEYS = ("render_psnr", "paper_psnr")


def restore_trial(record) -> dict:
    """A trial read back from JSON: ``null`` PSNRs become ``inf`` again."""
    record = dict(record)
    for key in PSNR_KEYS:
        if key in record and record[key] is None:
            record[key] = math.inf
    return record


def verdict(passed, detail=None) -> str:
    """A target's word for a report: ``PASS`` or ``FAIL`` (``detail`` in brackets), ``not measured`` for None."""
    if passed is None:
        return "not measured"
    word = "PASS" if passed else "FAIL"
    return word if detail is None else f"{word} ({detail})"


def fmt(value, spec=".2f", missing="–") -> str:
    """A number for a Markdown cell: ``inf`` as such, ``None``/NaN as a dash."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return missing
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return format(value, spec)


def mean(values):
    """Mean of a non-empty list (``inf`` propagates), ``None`` for an empty one."""
    values = list(values)
    return sum(values) / len(values) if values else None


def median(values):
    """Median of a non-empty list, ``None`` for an empty one."""
    values = sorted(values)
    if not values:
        return None
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else (values[mid - 1] + values[mid]) / 2


def markdown_table(headers, rows, left=1) -> str:
    """A GitHub Markdown table; the first ``left`` columns left aligned (names), the others right."""
    lines = [
        "| " + " | ".join(headers) + " |",
        "|" + "|".join(["---"] * left + ["---:"] * (len(headers) - left)) + "|",
    ]
    lines.extend("| " + " | ".join(str(cell) for cell in row) + " |" for row in rows)
    return "\n".join(lines)


# --------------------------------------------------------------------------- files


class ResultFiles:
    """``NAME.json`` and ``NAME.md`` in an output folder, rewritten together.

    Parameters
    ----------
    out : path
        Folder; created when first written.
    name : str
        Base name, e.g. ``"paper_table"``.
    """

    def __init__(self, out, name):
        self.out = Path(out)
        self.json = self.out / f"{name}.json"
        self.md = self.out / f"{name}.md"

    def load(self) -> dict | None:
        """The recorded results, or ``None`` when there are none yet."""
        if not self.json.is_file():
            return None
        try:
            with open(self.json, encoding="utf-8") as f:
                data = json.load(f)
        except (OSError, ValueError) as error:
            raise BenchError(f"{self.json}: cannot resume from it ({error}); "
                             "move it away or run without --resume") from None
        if not isinstance(data, dict):
            raise BenchError(f"{self.json}: not a benchmark result file; move it away or run without --resume")
        return data

    def write(self, data: dict, markdown: str) -> None:
        """Replace both files (JSON strictly valid: ``inf`` written as ``null``)."""
        self.out.mkdir(parents=True, exist_ok=True)
        write_atomic(self.json, json.dumps(jsonable(data), indent=1, allow_nan=False) + "\n")
        write_atomic(self.md, markdown.rstrip("\n") + "\n")


# --------------------------------------------------------------------------- progress


def bars_enabled() -> bool:
    """Progress bars only on an interactive terminal (never in logs or pipes)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def progress_bar(**kwargs):
    """A tqdm bar on stderr, disabled when stderr is not a terminal."""
    kwargs.setdefault("file", sys.stderr)
    kwargs.setdefault("disable", not bars_enabled())
    kwargs.setdefault("dynamic_ncols", True)
    return tqdm(**kwargs)


@contextmanager
def fraction_bar(desc, **kwargs):
    """A 0-100 % bar; yields the ``progress(fraction)`` callback reconstructions take."""
    kwargs.setdefault("leave", False)
    bar = progress_bar(total=100, desc=desc, unit="%",
                       bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}<{remaining}]", **kwargs)

    def progress(fraction):
        bar.update(max(0.0, min(1.0, float(fraction))) * 100 - bar.n)

    try:
        yield progress
    finally:
        bar.close()


def log(message) -> None:
    """One line of progress to stderr, without breaking a progress bar."""
    tqdm.write(str(message), file=sys.stderr)
