"""The project's tools (``scripts/*.py``) and studies (``studies/<topic>/*.py``), not part of the
package, loaded as modules for tests."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "scripts"
STUDIES = REPO / "studies"


def _load(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_script(name: str) -> ModuleType:
    """``scripts/<name>.py`` as a module."""
    return _load(SCRIPTS / f"{name}.py")


def load_study(topic: str, name: str) -> ModuleType:
    """``studies/<topic>/<name>.py`` as a module."""
    return _load(STUDIES / topic / f"{name}.py")
