"""Checks of command-line values, made before a command does any work.

Numbers are checked by argparse itself (``type=positive_int`` and friends), so a bad one is a
usage error naming the flag; paths are checked by the command before it starts (a folder that
names a file, a folder or file that cannot be written). Every failure is one line: the
:class:`Parser` prints its usage errors that way too.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import NoReturn

from safectrl.errors import ConfigError


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit code 2), pointing at
    ``--help`` instead of printing the usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def positive_int(text: str) -> int:
    """An integer >= 1 (argparse ``type``)."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (argparse ``type``): a seed."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (argparse ``type``): a noise level."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _nearest_existing(path: Path) -> Path:
    parent = path.absolute()
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    return parent


def _can_write_in(folder: Path) -> str | None:
    """None when a file can be made in ``folder`` (tried with a temporary file, removed at once),
    else the reason."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def writable_folder(flag: str, value: str | os.PathLike[str]) -> Path:
    """``value`` as a folder that exists or can be made, and can be written in."""
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {value}: names a file, not a folder; give a folder (new or existing)")
    parent = _nearest_existing(path)
    if not parent.is_dir():
        raise ConfigError(f"{flag} {value}: {parent} is a file, so the folder cannot be made; give another folder")
    why = _can_write_in(parent)
    if why is not None:
        raise ConfigError(f"{flag} {value}: cannot write in {parent} ({why}); give a folder you can write to")
    return path


def writable_file(flag: str, value: str | os.PathLike[str]) -> Path:
    """``value`` as a file that can be written (it may exist; its folder may still have to be made)."""
    path = Path(value)
    if str(value).endswith(("/", os.sep)) or path.is_dir():
        raise ConfigError(f"{flag} {value}: names a folder, not a file; give a file name (like results.json)")
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{flag} {value}: the file exists and cannot be written; give another file")
    parent = _nearest_existing(path.parent)
    if not parent.is_dir():
        raise ConfigError(f"{flag} {value}: {parent} is a file, so the file's folder cannot be made; give another path")
    why = _can_write_in(parent)
    if why is not None:
        raise ConfigError(f"{flag} {value}: cannot write in {parent} ({why}); give a path you can write to")
    return path


def existing_folder(what: str, value: str | os.PathLike[str], hint: str) -> Path:
    """``value`` as a folder that exists; else a ConfigError saying what it should be (``hint``)."""
    path = Path(value)
    if not path.exists():
        raise ConfigError(f"{what} {value} does not exist: {hint}")
    if not path.is_dir():
        raise ConfigError(f"{what} {value} is a file, not a folder: {hint}")
    return path


def stdout_is_a_closed_pipe() -> None:
    """After a BrokenPipeError: point stdout at /dev/null, so that Python's flush at exit does
    not raise again (the recipe of the Python docs, 'Note on SIGPIPE')."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout is not a real file (captured in a test)
        pass
