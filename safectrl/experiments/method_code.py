"""The identity of a user's method's code, recorded by its runs and part of their identity
(:func:`code_identity`), so that a run of a changed method is "changed", never reused silently:
the package's version where it has one, and a sha256 of each of its source files.

The built-in methods have none: their code is safectrl's, whose commit every run records and
``compare`` announces (:func:`safectrl.store.provenance.code_changes`)."""

from __future__ import annotations

import functools
import hashlib
import sys
import sysconfig
import types
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

from safectrl.errors import ConfigError


def code_identity(entry: Any, source: str, target: str, version: str | None = None, *,
                  where: str = "") -> dict[str, Any]:
    """What a run records of a user's method's code, part of its identity: ``target`` (the import
    path an ``entry:`` source names), the ``version`` of its package when it has one
    (importlib.metadata), and a sha256 of each of its source files (``files``, by their path from
    the folder that holds the package, ``my_pkg/filters.py``: the same on every machine) and of
    all of them together (``sha256``).

    Its source files are every ``.py`` file of the top-level package of the path's module (a
    helper module of that package is part of the method), or that module's file when it is not in
    a package; for a script's ``__main__``, the script (or, run by a tool that gives it no file,
    the files its functions were compiled from). A method whose code is in no file (typed at a
    prompt) is refused: its runs could not be told from those of another version."""
    module_name = target.split(":")[0]
    module = sys.modules[module_name]
    top = module_name.split(".")[0]
    own_file = Path(module.__file__) if getattr(module, "__file__", None) else None
    if module_name == "__main__":
        files = [own_file] if own_file else _function_files(entry, "__main__")
        named = {f.resolve(): f.name for f in files if f.is_file()}
    else:
        package = sys.modules.get(top, module)
        folders = [Path(p).resolve() for p in getattr(package, "__path__", [])]
        if folders:  # a package: every module of it, named from the folder that holds it
            named = {f.resolve(): f.resolve().relative_to(folder.parent).as_posix()
                     for folder in folders for f in folder.rglob("*.py") if "__pycache__" not in f.parts}
        else:
            named = {own_file.resolve(): own_file.name} if own_file and own_file.is_file() else {}
    if not named:
        raise ConfigError(f"{where}: {source!r} has no source file (defined at a prompt?), so its runs could not be "
                          "told from those of a changed version; define it in a module file or a script")
    digests = {name: hashlib.sha256(path.read_bytes()).hexdigest() for path, name in sorted(named.items(),
                                                                                          key=lambda kv: kv[1])}
    whole = hashlib.sha256("".join(f"{k}\0{v}\n" for k, v in digests.items()).encode()).hexdigest()
    version = version if version is not None else (_package_version(top) if module_name != "__main__" else None)
    out: dict[str, Any] = {"target": target} if target != source else {}
    if version is not None:
        out["version"] = version
    return {**out, "sha256": whole, "files": digests}


def _function_files(entry: Any, module_name: str) -> list[Path]:
    """The files of the functions ``entry`` is made of that ``module_name`` defines: its ``run``,
    ``load`` and ``run_batched`` and the functions their closures hold (as a builder's closures
    hold the user's functions), bound methods and ``functools.partial`` followed; the standard
    library's files left out."""
    stdlib = Path(sysconfig.get_paths()["stdlib"]).resolve()
    seen: set[int] = set()
    files: set[Path] = set()
    todo: list[Any] = [entry.run, entry.load, entry.run_batched]
    while todo and len(seen) < 1000:
        obj = todo.pop()
        if obj is None or id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, functools.partial):
            todo.extend([obj.func, *obj.args, *obj.keywords.values()])
            continue
        obj = getattr(obj, "__func__", obj)  # a bound method's function
        code = getattr(obj, "__code__", None)
        if not isinstance(code, types.CodeType):
            continue
        path = Path(code.co_filename)
        if getattr(obj, "__module__", None) == module_name and path.is_file() and stdlib not in path.resolve().parents:
            files.add(path)
        todo.extend(cell.cell_contents for cell in (obj.__closure__ or ()) if _filled(cell))
    return sorted(files)


def _filled(cell: Any) -> bool:
    try:
        _ = cell.cell_contents
    except ValueError:  # an empty cell
        return False
    return True


@lru_cache(maxsize=64)
def _package_version(top: str) -> str | None:
    """The version of the installed distribution that provides the top-level package ``top``."""
    for dist in metadata.packages_distributions().get(top, []):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return None


__all__ = ["code_identity"]
