"""``python -m workbench.cli ...``: the ``fcpid`` command."""

import sys

from workbench.cli import main

sys.exit(main())
