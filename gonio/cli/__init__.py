"""The ``gonio`` command: a thin layer over the library.

Each command group is one module: :mod:`~gonio.cli.tables` (``render``,
``eval``, ``trial``), :mod:`~gonio.cli.materials`, :mod:`~gonio.cli.bench`, :mod:`~gonio.cli.rig`
(``sim``, ``rig``, ``plan``), :mod:`~gonio.cli.acquire` (``acquire``,
``demo``), :mod:`~gonio.cli.serve` and :mod:`~gonio.cli.export`.  Each subcommand is one ``add_<name>``
function that registers its parser and one ``cmd_<name>`` function that
calls the library and prints; the work itself lives in library functions the
API calls too (:func:`gonio.reconstruction.trial.run_trial`,
:func:`gonio.acquisition.session.acquire`, :mod:`gonio.bench`).

Errors a user can cause (a missing or malformed file, a bad option value, a
folder that cannot be written, an unknown run, a rig that does not answer)
print one line ``gonio: error: ...`` on stderr and exit with status 2, never
a traceback: :data:`ERROR_STATUS` is the one table of what ends how.
Progress bars go to stderr, and only when it is a terminal, so ``--json``
output on stdout stays pure JSON::

    from gonio.cli import main

    status = main(["plan", "--rate", "5%", "-o", "plan.json"])
"""

from __future__ import annotations

import argparse
import shlex
import sys

from .. import __version__
from ..errors import GonioError, one_line
from .acquire import add_acquire, add_demo
from .bench import add_bench
from .export import add_export
from .fit import add_fit
from .materials import add_materials
from .options import PROG, Parser, UsageError
from .prior import add_prior
from .rig import add_plan, add_rig, add_sim
from .serve import add_serve
from .tables import add_eval, add_render, add_trial

__all__ = ["ERROR_STATUS", "PROG", "UsageError", "build_parser", "main", "one_line"]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

#: Exit status of each exception a command can end with; the first class that matches wins.  Every
#: error gonio raises on purpose derives from GonioError (a usage mistake, a bad file, an unknown run,
#: a device that cannot go on); OSError is a missing folder or a permission.  Anything else is a bug
#: and keeps its traceback.
ERROR_STATUS = (
    (GonioError, EXIT_USAGE),
    (OSError, EXIT_USAGE),
    (KeyboardInterrupt, EXIT_INTERRUPTED),
)

#: Registration functions of the subcommands, in the order ``gonio --help`` lists them.
COMMANDS = (add_render, add_eval, add_trial, add_fit, add_materials, add_prior, add_bench, add_sim, add_rig, add_plan,
            add_acquire, add_demo, add_serve, add_export)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description="Sparse BRDF acquisition reconstructed by compressive sensing.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command_name", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def exit_status(error) -> int | None:
    """The status :data:`ERROR_STATUS` gives ``error``, or None (a bug)."""
    for kind, status in ERROR_STATUS:
        if isinstance(error, kind):
            return status
    return None


def _message(error, args) -> str:
    """The one line that reports ``error`` on stderr (never more than one, whatever the error's text)."""
    if isinstance(error, KeyboardInterrupt):
        hint = ""
        if getattr(args, "bench", None):
            hint = f"; the results so far are in {args.out}, run the same command with --resume to go on"
        return one_line(f"{PROG}: interrupted{hint}")
    if isinstance(error, OSError):
        where = f"{error.filename}: " if error.filename else ""
        return one_line(f"{PROG}: error: {where}{error.strerror or error}")
    return one_line(f"{PROG}: error: {error}")


def main(argv=None) -> int:
    """Run ``gonio`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    try:
        args = build_parser().parse_args(argv)
        args.command = shlex.join([PROG, *argv])
        args.func(args)
    except BaseException as error:
        status = exit_status(error)
        if status is None:
            raise
        print(_message(error, args), file=sys.stderr)
        return status
    return 0
