"""``python -m safectrl ...``: the same as the ``safectrl`` command."""

import sys

from safectrl.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
