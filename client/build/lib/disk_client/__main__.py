"""``python -m disk_client``: the ``disk-client`` command line."""

import sys

from .cli import main

sys.exit(main())
