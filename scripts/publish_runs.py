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
an error (a changed run must not be overwritten silently). A shared stage already published
under the same key (the hash of everything it is made from) but made again (a grid folder lost
and rebuilt: a guide's episodes then differ in their timing column only) keeps the published
copy, which the published runs read, and is listed. Each file is copied to a temporary
name and renamed, so a crash leaves no half-written file.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from safectrl.store import results

SKIP = {".lock", ".owner.json", "progress.json"}


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.publish.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _listed(folder: Path) -> dict[str, int]:
    """The files a folder's DONE lists, with their sizes (an old-format DONE lists none)."""
    try:
        files = json.loads((folder / "DONE").read_text(encoding="utf-8")).get("files", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return {name: int(entry.get("size", -1)) for name, entry in files.items()} if isinstance(files, dict) else {}


def _checksums(folder: Path) -> dict[str, str]:
    files = json.loads((folder / "DONE").read_text(encoding="utf-8")).get("files", {})
    return {name: entry.get("sha256", "") for name, entry in files.items()}


def plan(src: Path, max_bytes: int) -> tuple[list[tuple[Path, list[str], bool]], list[str]]:
    """What to copy: (folder, its files to copy, whether it is a shared stage) and what is left
    out, with the reason. A run is copied whole or not at all (a run without one of its files
    would not verify); a shared stage without its large files (its checkpoint, the transitions)
    is copied for its episodes and weights: it is read by a report, never reused by a grid (it
    does not verify, and ``stages_ready`` does not count it)."""
    todo, left_out = [], []
    for status in results.scan(src):
        if status.state != "complete":
            if status.state == "unverified":
                left_out.append(f"{status.path.relative_to(src)}: an old-format run (seal it first: "
                                "safectrl seal)")
            continue
        files = _listed(status.path)
        big = {n: b for n, b in files.items() if b > max_bytes}
        if big:
            left_out.append(f"{status.path.relative_to(src)}: the whole run, its "
                            + ", ".join(f"{n} ({b / 1e3:,.0f} kB)" for n, b in big.items()) + " over the cap")
            continue
        todo.append((status.path, sorted(files), False))
    for done in sorted(src.glob("_shared/*/seed=*/*/DONE")):
        files = _listed(done.parent)
        keep = sorted(n for n, b in files.items() if 0 <= b <= max_bytes)
        left_out += [f"{done.parent.relative_to(src)}/{n} ({b / 1e3:,.0f} kB)" for n, b in files.items()
                     if n not in keep]
        todo.append((done.parent, keep, True))
    return todo, left_out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--max-bytes", type=int, default=2_000_000)
    args = parser.parse_args(argv)
    todo, left_out = plan(args.src, args.max_bytes)
    clashes = [f"{args.dst / folder.relative_to(args.src)}" for folder, _, stage in todo
               if not stage and (args.dst / folder.relative_to(args.src) / "DONE").is_file()
               and _checksums(args.dst / folder.relative_to(args.src)) != _checksums(folder)]
    if clashes:  # before anything is copied
        raise SystemExit(f"{len(clashes)} folder(s) in {args.dst} hold another run than {args.src} (other files): "
                         f"{', '.join(clashes[:3])}{' ...' if len(clashes) > 3 else ''}; move them away first")
    copied = kept = 0
    for folder, files, stage in todo:
        dst = args.dst / folder.relative_to(args.src)
        if stage and (dst / "DONE").is_file() and _checksums(dst) != _checksums(folder):
            kept += 1  # the same stage made again (its key is what it is made from): the published one stays
            left_out.append(f"{folder.relative_to(args.src)}: made again; the published copy is kept")
            continue
        missing = [n for n in files if not (dst / n).is_file()
                   or (dst / n).stat().st_size != (folder / n).stat().st_size]
        if (dst / "DONE").is_file() and not missing:
            kept += 1
            continue
        for name in missing:
            _copy(folder / name, dst / name)
        _copy(folder / "DONE", dst / "DONE")  # last: a copy without DONE is not a run
        copied += 1
    print(f"{copied} folder(s) copied or completed, {kept} already there, into {args.dst}")
    for line in left_out:
        print(f"  left out: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
