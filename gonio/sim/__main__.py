"""``python -m gonio.sim ARGS``: the same as ``gonio sim ARGS``."""

import sys

from ..cli import main

sys.exit(main(["sim", *sys.argv[1:]]))
