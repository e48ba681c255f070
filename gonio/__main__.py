"""``python -m gonio``: the ``gonio`` command."""

import sys

from .cli import main

sys.exit(main())
