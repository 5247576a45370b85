"""The report being written: its document, and the CSV tables and PNG figures written beside it,
with the paths it names made relative to it (:class:`ReportWriter`). Each section of the report
(:mod:`safectrl.report.document` and the modules it calls) writes through one."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pandas as pd

from safectrl.io import atomic_path
from safectrl.report.inputs import ReportInput
from safectrl.report.markup import Document
from safectrl.report.stats import in_phase


class ReportWriter:
    """The report being written: the document, and the CSV tables and PNG figures beside it."""

    def __init__(self, inp: ReportInput, out: Path, reps: int) -> None:
        self.inp, self.out, self.reps = inp, out, reps
        self.df = inp.episodes
        self.train = in_phase(self.df, "train")
        self.doc = Document()
        self.tables: dict[str, Path] = {}
        self.figures: dict[str, Path] = {}

    def csv(self, name: str, frame: pd.DataFrame) -> None:
        """Write ``frame`` as ``table_<name>.csv`` beside the report (atomically), under ``name``."""
        with atomic_path(self.out / f"table_{name}.csv") as tmp:
            frame.to_csv(tmp, index=False)
        self.tables[name] = self.out / f"table_{name}.csv"

    def figure(self, name: str, path: Path | None, caption: str, missing: str | None = None) -> None:
        """Put a written figure (``path``) on the page with its caption, under ``name``; with no
        figure (``None``), the sentence ``missing`` says why, if given."""
        if path is None:
            if missing:
                self.doc.p(missing)
            return
        self.figures[name] = path
        self.doc.image(path.name, caption)

    def scrub(self, text: str) -> str:
        """``text`` with every absolute path of the results and report folders (as given and resolved)
        made relative to the report, so that a committed report names no folder of this machine."""
        roots = {self.inp.root, self.inp.root.resolve(), self.out, self.out.resolve()}
        for path in sorted((p for p in roots if p.is_absolute()), key=lambda p: -len(str(p))):
            rel = self.rel(path)
            text = re.sub(r"(?<![\w.~/-])" + re.escape(str(path)), lambda _, *, rel=rel: rel, text)
        return text

    def rel(self, path: Path) -> str:
        """``path`` relative to the report's folder (never an absolute path of this machine); a
        path outside the git work tree the report is written in (a runner's scratch folder, which
        is not committed with it) as ``<outside the repository>/<its name>``, with its parent's
        name when it is a comparison's ``runs`` folder (``<outside the repository>/ser/runs``)."""
        if not self.inside(path):
            p = Path(path).resolve()
            return f"<outside the repository>/{p.parent.name + '/' if p.name == 'runs' else ''}{p.name}"
        return Path(os.path.relpath(Path(path).resolve(), self.out.resolve())).as_posix()

    def inside(self, path: Path) -> bool:
        """Whether ``path`` is in the git work tree of the report's folder (True when the report is
        not in one: then every path is given relative to it)."""
        top = next((p for p in [self.out.resolve(), *self.out.resolve().parents] if (p / ".git").exists()), None)
        return top is None or Path(path).resolve().is_relative_to(top)


__all__ = ["ReportWriter"]
