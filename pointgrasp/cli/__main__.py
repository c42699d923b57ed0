"""``python -m pointgrasp.cli``: the ``pointgrasp`` command."""

import sys

from pointgrasp.cli import main

sys.exit(main())
