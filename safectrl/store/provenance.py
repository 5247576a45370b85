"""What a run's record says about the code and libraries that made it: the versions every run
records (:func:`versions`), those that are part of its identity (:data:`IDENTITY_VERSIONS`), and
the note ``compare`` prints when it reuses runs another commit of safectrl made
(:func:`code_changes`)."""

from __future__ import annotations

import os
import platform
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

from safectrl.errors import ConfigError
from safectrl.store.results import read_config

PACKAGES = ("numpy", "torch", "mujoco", "casadi", "pin", "gymnasium")
"""The libraries whose versions every run records (with python's and safectrl's)."""
IDENTITY_VERSIONS = ("python", *PACKAGES)
"""The recorded versions that are part of a run's identity: a run made with another torch or
MuJoCo is "changed", not reused. The code's own commit is not (every commit would invalidate every
run): reusing runs made by another commit is announced by :func:`code_changes` instead."""


# ---------------------------------------------------------------------------------------------
# What a run records


@lru_cache(maxsize=1)
def versions() -> dict[str, Any]:
    """safectrl's version, its git commit (None outside a checkout) and whether the checkout had
    uncommitted changes, python's and :data:`PACKAGES`' versions."""
    out: dict[str, Any] = {}
    try:
        out["safectrl"] = metadata.version("safectrl")
    except metadata.PackageNotFoundError:
        out["safectrl"] = None
    here = Path(__file__).resolve().parent
    commit = dirty = None
    # GIT_OPTIONAL_LOCKS=0: 'git status' only reads; without it, it refreshes the checkout's index
    # under index.lock, which a git killed meanwhile (a run's process stopped, a file size limit)
    # leaves behind, and which makes the user's next git command fail
    quiet = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}
    try:
        top = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             env=quiet)
        if top.returncode == 0:
            commit = top.stdout.strip()
            status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, timeout=10, env=quiet)
            dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    out["git_commit"], out["git_dirty"] = commit, dirty
    out["python"] = platform.python_version()
    for pkg in PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def code_changes(states: Iterable[Any]) -> str | None:
    """A note on the complete runs to be reused that another state of safectrl's code made (another
    git commit, or a checkout with uncommitted changes), grouped by commit; None if there are none
    or this checkout is not a git one. Their numbers are that code's: the note says so, and how to
    redo them."""
    here = versions()
    if here["git_commit"] is None:
        return None
    by_commit: dict[str, int] = {}
    for state in states:
        if state.status != "complete":
            continue
        try:
            rec = read_config(state.spec.store.path).get("versions") or {}
        except ConfigError:
            continue
        commit = rec.get("git_commit")
        if commit == here["git_commit"] and not rec.get("git_dirty"):
            continue
        key = ("unknown" if commit is None
               else commit[:10] + (" (with uncommitted changes)" if rec.get("git_dirty") else ""))
        by_commit[key] = by_commit.get(key, 0) + 1
    if not by_commit:
        return None
    n = sum(by_commit.values())
    groups = ", ".join(f"{c}: {k}" for c, k in sorted(by_commit.items(), key=lambda kv: -kv[1]))
    return (f"note: {n} complete run(s) are reused that other code made (commit {groups}; this checkout: "
            f"{here['git_commit'][:10]}{' with uncommitted changes' if here['git_dirty'] else ''}). Their settings, "
            "task and libraries match; their numbers are as that code made them. To redo them, delete their "
            "folders (or use a new --out).")


__all__ = ["IDENTITY_VERSIONS", "PACKAGES", "code_changes", "versions"]
