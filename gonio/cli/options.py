"""What every ``gonio`` command shares: the parser class, the option types and the output helpers.

The option types are ``type=`` callables for argparse: each turns the text
of an option into its value or raises :class:`argparse.ArgumentTypeError`
with a message that says what is accepted, which the parser turns into one
line ``gonio: error: argument --rate: ...``::

    p.add_argument("--rate", type=options.rate, required=True)
    p.add_argument("--seeds", type=options.positive_int, default=1)

:class:`UsageError` is what a command raises for a request it cannot do;
:func:`gonio.cli.main` prints it as one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from ..errors import GonioError
from ..jsonable import jsonable

PROG = "gonio"

JSON_NOTE = ("With --json, infinite figures (a perfect match: PSNR of identical renders) are "
             "written as null, since JSON has no infinity.")


class UsageError(GonioError):
    """Something the user asked for cannot be done; the message says what and what is accepted."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``gonio: error: ...``."""

    def error(self, message):
        raise UsageError(f"{message} (see '{self.prog} --help')")


# --------------------------------------------------------------------------- option types


def rate(text):
    """A sampling rate: a fraction in (0, 1] such as ``0.05``, or a percentage such as ``5%``."""
    from ..reconstruction.trial import check_rate

    t = str(text).strip()
    try:
        value = float(t[:-1]) / 100 if t.endswith("%") else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"rate {text!r} is not a number; give a fraction in (0, 1], e.g. 0.05 (or 5%)") from None
    try:
        return check_rate(value)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def block(text):
    """A block shape ``AxBxC`` (``10x10x10``)."""
    from ..reconstruction.sampling import parse_block

    try:
        return parse_block(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


#: The largest integer an option takes (an SQLite integer; a seed, a run id, a count).
MAX_INT = 2 ** 63 - 1
#: The most seeds a benchmark runs (each is a full reconstruction per material and rate).
MAX_SEEDS = 1000


def _integer(text, minimum, maximum):
    try:
        value = int(text) if len(str(text)) <= 40 else None
    except ValueError:
        value = None
    if value is None or not minimum <= value <= maximum:
        accepted = f">= {minimum} (and below 2**63)" if maximum == MAX_INT else f"in {minimum}..{maximum}"
        raise argparse.ArgumentTypeError(f"{_shown(text)} is not an integer {accepted}")
    return value


def _shown(text):
    text = repr(text)
    return text if len(text) <= 40 else text[:37] + "..."


def _float(text):
    """``float(text)``, or NaN for text that is not a number (which every range check below refuses)."""
    try:
        return float(text)
    except ValueError:
        return math.nan


def non_negative_int(text):
    return _integer(text, 0, MAX_INT)


def positive_int(text):
    return _integer(text, 1, MAX_INT)


def seeds(text):
    """A number of seeds, 1..MAX_SEEDS."""
    return _integer(text, 1, MAX_SEEDS)


def exposure(text):
    """An exposure in ms: > 0 and at most :data:`~gonio.acquisition.plan_file.MAX_EXPOSURE_MS`."""
    from ..acquisition.plan_file import MAX_EXPOSURE_MS

    value = _float(text)
    if not (math.isfinite(value) and 0 < value <= MAX_EXPOSURE_MS):
        raise argparse.ArgumentTypeError(f"exposure {_shown(text)} is not a number of ms > 0 and at most "
                                         f"{MAX_EXPOSURE_MS:g}")
    return value


def exposure_setting(text):
    """``"auto"`` (the automatic exposure policy) or an exposure in ms, as :func:`exposure` takes it."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return exposure(text)
    except argparse.ArgumentTypeError as error:
        raise argparse.ArgumentTypeError(f"{error}, or 'auto'") from None


def max_exposure(text):
    """The automatic policy's longest exposure in ms: > 0 and at most the rig protocol's 10000."""
    from ..acquisition.exposure import MAX_AUTO_EXPOSURE_MS

    value = _float(text)
    if not (math.isfinite(value) and 0 < value <= MAX_AUTO_EXPOSURE_MS):
        raise argparse.ArgumentTypeError(f"max exposure {_shown(text)} is not a number of ms > 0 and at most "
                                         f"{MAX_AUTO_EXPOSURE_MS:g}")
    return value


def exposure_target(text):
    """The automatic policy's target share of full well, in its accepted range (0.01 to 0.95)."""
    from ..acquisition.exposure import TARGET_RANGE

    low, high = TARGET_RANGE
    value = _float(text)
    if not (math.isfinite(value) and low <= value <= high):
        raise argparse.ArgumentTypeError(f"exposure target {_shown(text)} is not a share of full well from "
                                         f"{low:g} to {high:g}")
    return value


def add_exposure_options(p, default, what):
    """``--exposure auto|MS`` (default ``default``), ``--max-exposure-ms``, ``--exposure-target`` on ``p``."""
    p.add_argument("--exposure", type=exposure_setting, default=default, metavar="auto|MS",
                   help=f"'auto': each reading's exposure chosen so its brightest channel nears the target share "
                        f"of full well, within a time budget of 1.15x the plan at 10 ms; or a fixed exposure in "
                        f"ms ({what})")
    p.add_argument("--max-exposure-ms", type=max_exposure, default=None, metavar="MS",
                   help="with --exposure auto: the longest exposure (default 1000)")
    p.add_argument("--exposure-target", type=exposure_target, default=None, metavar="SHARE",
                   help="with --exposure auto: the share of full well aimed at (default 0.5)")


def exposure_budget(text):
    """An auto plan's time budget, as a ratio of the fixed 10 ms plan's time."""
    from ..acquisition.exposure import BUDGET_RATIO_RANGE

    low, high = BUDGET_RATIO_RANGE
    value = _float(text)
    if not (math.isfinite(value) and low <= value <= high):
        raise argparse.ArgumentTypeError(f"exposure budget {_shown(text)} is not a ratio of the fixed 10 ms plan's "
                                         f"time from {low:g} to {high:g}")
    return value


def add_budget_option(p):
    """``--exposure-budget RATIO`` on ``p`` (a command that makes a plan)."""
    p.add_argument("--exposure-budget", type=exposure_budget, default=None, metavar="RATIO",
                   help="with --exposure auto: the plan's rig time at most RATIO x the same plan's at 10 ms "
                        "(default 1.15)")


def add_method_options(p):
    """``--method fast|prior`` and ``--prior PRIOR.npz|default``: how the final table is made."""
    p.add_argument("--method", choices=("fast", "prior"), default=None,
                   help="the final table's method: prior (fast's solve with a learned prior filling what no "
                        "reading covers; the default when a prior is available: --prior given or the default "
                        "prior built) or fast (the default otherwise)")
    p.add_argument("--prior", metavar="PRIOR.npz", default=None,
                   help="the learned prior of --method prior: a file of gonio prior train, or 'default' (the "
                        "MERL fits without the six seeds, trained into the cache on first use)")


def announce(line):
    """``gonio: LINE`` on stderr: work a user should know is under way (the default prior being trained)."""
    import sys

    print(f"{PROG}: {line}", file=sys.stderr, flush=True)


def method_and_prior(args):
    """``(method, Prior or None)`` of ``--method``/``--prior``
    (:func:`gonio.reconstruction.prior_store.choose_method`; a bad prior is a PriorError, one line as every
    GonioError)."""
    from ..reconstruction.prior_store import choose_method

    return choose_method(args.method, args.prior, announce=announce)


def method_prior(args):
    """The :class:`~gonio.reconstruction.prior.Prior` of ``--method``/``--prior`` (None for ``fast``)."""
    return method_and_prior(args)[1]


def exposure_arguments(args):
    """``{"exposure", "max_exposure_ms", "exposure_target"[, "exposure_budget"]}`` of parsed options (None: not given).

    ``exposure_budget`` is there when the command has ``--exposure-budget``
    (:func:`add_budget_option`).  Raises :class:`UsageError` for an auto
    option with a fixed exposure.
    """
    picked = {"exposure": args.exposure, "max_exposure_ms": args.max_exposure_ms,
              "exposure_target": args.exposure_target}
    if hasattr(args, "exposure_budget"):
        picked["exposure_budget"] = args.exposure_budget
    if args.exposure != "auto" and any(picked[key] is not None for key in picked if key != "exposure"):
        shown = "no --exposure" if args.exposure is None else f"--exposure {args.exposure:g}"
        raise UsageError(f"--max-exposure-ms, --exposure-target and --exposure-budget go with --exposure auto, "
                         f"not {shown}")
    return picked


def noise(text):
    """A relative standard deviation in 0..1."""
    from ..reconstruction.trial import MAX_NOISE

    value = _float(text)
    if not (math.isfinite(value) and 0 <= value <= MAX_NOISE):
        raise argparse.ArgumentTypeError(
            f"noise {_shown(text)} is not a relative standard deviation in 0..{MAX_NOISE:g} (e.g. 0.01 for 1 %)")
    return value


def non_negative_float(text):
    value = _float(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number >= 0")
    return value


def positive_float(text):
    value = _float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number > 0")
    return value


def finite_float(text):
    value = _float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number")
    return value


def probability(text):
    value = _float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a probability in [0, 1]")
    return value


def port(text):
    """A TCP port, 0 for any free one."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port {text!r} is not an integer in 0..65535 (0: any free port)")
    return value


# --------------------------------------------------------------------------- helpers


def builtin_names():
    """The built-in materials' names, for choices and help texts."""
    from ..reconstruction.materials import BUILTIN

    return list(BUILTIN)


def check_output(path):
    """Fail now, not after a long reconstruction, if ``path`` cannot be written."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{path}: is a folder; give a file name to write")
    if not path.parent.is_dir():
        raise UsageError(f"{path}: folder {path.parent} does not exist")


def print_json(obj):
    """Print ``obj`` as one line of strict JSON (infinities and NaN as null)."""
    print(json.dumps(jsonable(obj), allow_nan=False))


def print_metrics(values):
    """Print the three metrics of ``values``, one per line."""
    from ..reconstruction.metrics import metric_lines

    print("\n".join(metric_lines(values)))
