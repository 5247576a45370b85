"""Whether two comparison folders hold the same episodes: every run of the first is in the second,
and its ``episodes.parquet`` equals the other's in every column but the measured compute time.

A refactoring that must not change behaviour is checked by running one experiment from the
commit before and from the commit after into two folders, then::

    python scripts/same_episodes.py BEFORE AFTER

Exit status 0 when every run matches, 1 otherwise (each difference printed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

TIMED = ("compute_time_per_step",)
"""Columns measured in wall-clock time: they differ from run to run by construction."""


def episode_files(root: Path) -> dict[str, Path]:
    """``task/label/seed=k`` -> its episodes file, for every finished run below ``root``."""
    return {str(p.parent.relative_to(root)): p for p in sorted(root.glob("*/*/seed=*/episodes.parquet"))
            if not p.parent.relative_to(root).parts[0].startswith("_")}


def differences(before: Path, after: Path) -> list[str]:
    """One line per run that is missing from ``after`` or whose episodes differ."""
    old, new = episode_files(before), episode_files(after)
    out = [f"{name}: missing from {after}" for name in sorted(set(old) - set(new))]
    out += [f"{name}: only in {after}" for name in sorted(set(new) - set(old))]
    for name in sorted(set(old) & set(new)):
        a = pd.read_parquet(old[name]).drop(columns=list(TIMED), errors="ignore")
        b = pd.read_parquet(new[name]).drop(columns=list(TIMED), errors="ignore")
        if list(a.columns) != list(b.columns):
            out.append(f"{name}: columns differ ({sorted(set(a.columns) ^ set(b.columns))})")
        elif len(a) != len(b):
            out.append(f"{name}: {len(a)} episodes against {len(b)}")
        elif not a.equals(b):
            cols = [c for c in a.columns if not a[c].equals(b[c])]
            out.append(f"{name}: episodes differ in {', '.join(cols)}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    args = parser.parse_args(argv)
    for folder in (args.before, args.after):
        if not folder.is_dir():
            print(f"{folder}: not a folder; give two comparison folders", file=sys.stderr)
            return 2
    runs = len(episode_files(args.before))
    if runs == 0:
        print(f"{args.before}: no finished run (no */*/seed=*/episodes.parquet)", file=sys.stderr)
        return 2
    diffs = differences(args.before, args.after)
    for line in diffs:
        print(line)
    print(f"{runs} runs compared: {'the same episodes' if not diffs else f'{len(diffs)} differ'}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
