"""``python -m disk``: the ``disk`` command line."""

import sys

from .cli import main

sys.exit(main())
