"""Where the data files (robot models, task files) live.

In a checkout (or an editable install) they are the repository's ``models/`` and ``tasks/``
folders; in an installed wheel they are shipped inside the package as ``safectrl/_data/``.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """Return the folder ``name`` (``"models"`` or ``"tasks"``), installed or in the checkout."""
    for candidate in (_PACKAGE / "_data" / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    from safectrl.errors import ModelError

    raise ModelError(
        f"data folder {name!r} not found next to the safectrl package ({_PACKAGE}); "
        "reinstall safectrl (the wheel ships it as safectrl/_data/) or run from the checkout"
    )


def models_dir() -> Path:
    return data_dir("models")


def tasks_dir() -> Path:
    return data_dir("tasks")
