"""``python -m host.cli ...``: the ``fcpid`` command."""

import sys

from host.cli import main

sys.exit(main())
