"""``python -m safectrl ...``: the same as the ``safectrl`` command."""

import sys

from safectrl.cli.main import main

sys.exit(main())
