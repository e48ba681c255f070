"""``python -m gonio.cli``: the ``gonio`` command."""

import sys

from . import main

sys.exit(main())
