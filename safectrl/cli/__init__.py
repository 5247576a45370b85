"""The `safectrl` command."""

from safectrl.cli.main import main

__all__ = ["main"]
