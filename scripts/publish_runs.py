"""Copy the small files of a comparison folder's finished work into a folder to commit.

    python scripts/publish_runs.py /work/grid/paper results/paper [--max-bytes 2000000]

Copied: every sealed run (``<task>/<label>/seed=<k>`` with a ``DONE``) with the files its ``DONE``
lists that are at most ``--max-bytes`` (config, episodes, the policy's weights), and every
finished shared stage (``_shared/<task>/seed=<k>/<stage>-<key>`` with a ``DONE``) with its small
files (its episodes, the critic's weights), in the same layout, so that ``safectrl report`` of the
copy has the guides' pretraining episodes and the critics' heatmaps. Left out and listed: larger
files (the guides' checkpoints with their optimiser state, the critics' transitions, replay
buffers) and everything of runs not finished (locks, progress files, partial tables). A run
already in the destination with the same ``DONE`` is left as it is; one with another ``DONE`` is
an error (a changed run must not be overwritten silently). Each file is copied to a temporary
name and renamed, so a crash leaves no half-written file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from safectrl.experiments import results

SKIP = {".lock", ".owner.json", "progress.json"}


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.publish.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def publish_folder(src: Path, dst: Path, listed: list[str], max_bytes: int, left_out: list[str]) -> bool:
    """Copy ``src``'s DONE and its listed files of at most ``max_bytes`` to ``dst``; False if
    ``dst`` already holds the same DONE."""
    done = (src / "DONE").read_bytes()
    if (dst / "DONE").is_file():
        if (dst / "DONE").read_bytes() == done:
            return False
        raise SystemExit(f"{dst} holds another DONE than {src}: a different run; move it away first")
    for name in listed:
        path = src / name
        if not path.is_file() or path.name in SKIP:
            continue
        if path.stat().st_size > max_bytes:
            left_out.append(f"{path} ({path.stat().st_size / 1e6:.1f} MB)")
            continue
        _copy(path, dst / name)
    _copy(src / "DONE", dst / "DONE")  # last: a copy without DONE is not a run
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--max-bytes", type=int, default=2_000_000)
    args = parser.parse_args(argv)
    left_out: list[str] = []
    copied = kept = 0
    for status in results.scan(args.src):
        if status.state != "complete":
            continue
        files = list(json.loads((status.path / "DONE").read_text())["files"])
        rel = status.path.relative_to(args.src)
        if publish_folder(status.path, args.dst / rel, files, args.max_bytes, left_out):
            copied += 1
        else:
            kept += 1
    stages = 0
    for done in sorted(args.src.glob("_shared/*/seed=*/*/DONE")):
        folder = done.parent
        files = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != "DONE"]
        if publish_folder(folder, args.dst / folder.relative_to(args.src), files, args.max_bytes, left_out):
            stages += 1
    print(f"{copied} run(s) copied, {kept} already there, {stages} shared stage(s) copied into {args.dst}")
    for line in left_out:
        print(f"  left out: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
