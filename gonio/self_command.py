"""The command line that runs this same gonio in a child process.

gonio starts itself as a subprocess in several places: the launcher starts
``gonio sim`` for the demo, the API service and the benches; the benches
start ``gonio serve`` and ``gonio demo``.  ``python -m gonio`` alone would
put the working directory first on the child's ``sys.path``, so a folder
named ``gonio`` there (a user's checkout, an output folder) would shadow the
installed package and the child would fail or run other code.  ``-P``
(Python 3.11+) leaves the working directory out, while ``PYTHONPATH`` and
the installed (or editable) package are honoured as usual::

    subprocess.Popen(gonio_command("sim", "--material", "glossy-plastic", "--pty"))
"""

from __future__ import annotations

import sys

__all__ = ["gonio_command"]


def gonio_command(*args) -> list[str]:
    """``[python, "-P", "-m", "gonio", *args]`` for the interpreter running now (``args`` as strings)."""
    return [sys.executable, "-P", "-m", "gonio", *map(str, args)]
