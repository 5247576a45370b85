"""The report's document: blocks (headings, paragraphs, lists, tables, images) rendered to both
markdown and a self-contained HTML page, and the number formats its tables use."""

from __future__ import annotations

import html
from typing import Any

import numpy as np

VERDICT_CLASSES = ("reproduced", "not reproduced", "inconclusive")
"""Cells with exactly this text are coloured in HTML (green, red, grey)."""


class Document:
    """An ordered list of blocks, rendered by :meth:`markdown` and :meth:`html`."""

    def __init__(self) -> None:
        self.blocks: list[tuple[str, Any]] = []

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def items(self, lines: list[str]) -> None:
        self.blocks.append(("ul", lines))

    def table(self, header: list[str], rows: list[list[str]], left: tuple[int, ...] = ()) -> None:
        """A table of text cells; the columns at the indices ``left`` are left-aligned in HTML."""
        self.blocks.append(("table", (header, rows, left)))

    def image(self, name: str, caption: str) -> None:
        self.blocks.append(("img", (name, caption)))

    def markdown(self) -> str:
        out = []
        for kind, v in self.blocks:
            if kind == "h":
                out.append("#" * v[0] + " " + v[1])
            elif kind == "p":
                out.append(v)
            elif kind == "ul":
                out.append("\n".join(f"- {line}" for line in v))
            elif kind == "table":
                def cells(r: list[str]) -> str:
                    return "| " + " | ".join(c.replace("|", "\\|") for c in r) + " |"

                out.append("\n".join([cells(v[0]), "|" + "---|" * len(v[0])] + [cells(r) for r in v[1]]))
            else:
                out.append(f"![{v[1]}]({v[0]})\n\n*{v[1]}*")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        e = html.escape
        out = [(f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{e(title)}</title><style>"
                "body{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em;line-height:1.4}"
                "table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px solid #bbb;"
                "padding:3px 7px;text-align:right}th{background:#eee}img{max-width:100%}td.l{text-align:left}"
                ".reproduced{background:#d8f0d8}.not-reproduced{background:#f6d5d5}.inconclusive{background:#f1f1f1}"
                "figcaption{font-style:italic;font-size:90%}</style></head><body>")]

        def cell(i: int, c: str, left: tuple[int, ...]) -> str:
            cls = " ".join(([c.replace(" ", "-")] if c in VERDICT_CLASSES else []) + (["l"] if i in left else []))
            return f"<td class='{cls}'>{e(c)}</td>" if cls else f"<td>{e(c)}</td>"

        for kind, v in self.blocks:
            if kind == "h":
                out.append(f"<h{v[0]}>{e(v[1])}</h{v[0]}>")
            elif kind == "p":
                out.append(f"<p>{e(v)}</p>")
            elif kind == "ul":
                out.append("<ul>" + "".join(f"<li>{e(line)}</li>" for line in v) + "</ul>")
            elif kind == "table":
                head = "".join(f"<th>{e(c)}</th>" for c in v[0])
                body = "".join("<tr>" + "".join(cell(i, c, v[2]) for i, c in enumerate(r)) + "</tr>" for r in v[1])
                out.append(f"<table><tr>{head}</tr>{body}</table>")
            else:
                out.append(f"<figure><img src='{e(v[0])}' alt='{e(v[1])}'><figcaption>{e(v[1])}</figcaption></figure>")
        return "\n".join(out) + "\n</body></html>\n"


def num(x: float, digits: int = 2) -> str:
    """``x`` with ``digits`` decimals; ``-`` for None and non-finite values."""
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def pm(mean: float, se: float) -> str:
    """``mean ± se`` (the ± part left out when ``se`` is not finite)."""
    return num(mean) + ("" if not np.isfinite(se) else f" ± {num(se)}")


def interval(value: float, low: float, high: float, digits: int = 2) -> str:
    """``value [low, high]`` (the interval left out when it is not finite)."""
    if not np.isfinite(low) or not np.isfinite(high):
        return num(value, digits)
    return f"{num(value, digits)} [{num(low, digits)}, {num(high, digits)}]"


def seconds(t: float) -> str:
    """A time per control step: µs below a millisecond, else ms; "not recorded" for NaN."""
    return "not recorded" if not np.isfinite(t) else (f"{t * 1e6:.1f} µs" if t < 1e-3 else f"{t * 1e3:.2f} ms")
