"""The methods as the report shows and compares them, every fact read from their catalogue entries
(:data:`~safectrl.experiments.catalogue.METHODS`) when it is asked for, so that a method added to
the catalogue is in every table, figure and claim without being named here: the report's order
of methods, their names and colours, and the roles the comparisons read (the subject, the
learners, the paper's baselines, the oracles).

    >>> from safectrl.report import methods
    >>> methods.method_order()[:3], methods.label("ppo_lag"), methods.colour("ser")
    (('ser', 'un', 'rp'), 'PPO-Lag', 'tab:red')
    >>> methods.learners(), methods.oracles()
    (('ser', 'un', 'rp', 'ppo_lag', 'cpo', 'rrl'), ('mpc', 'cbf', 'safety_layer'))

A ``method`` of the episode table is a label: a catalogue name, or a variant's own label (its
catalogue name in ``base_method``). Only catalogue names have roles; a variant is judged as its
catalogue method (:func:`safectrl.report.stats.labels_of`).
"""

from __future__ import annotations

import colorsys
import zlib
from typing import Any

import pandas as pd

from safectrl.errors import ConfigError
from safectrl.experiments import catalogue

SPARE_COLOURS = ("#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94", "#f7b6d2", "#c7c7c7",
                 "#dbdb8d", "#9edae5")
"""The colours of methods whose entry names none, in the report's order: first tab20's light
shades (the built-ins have its dark ones), then :func:`spare_colour`'s hues."""
_VARIANT_COLOURS = ("black", "goldenrod", "navy", "limegreen", "magenta", "teal", "maroon", "slateblue", "darkkhaki",
                    "crimson")
GOLDEN = (5 ** 0.5 - 1) / 2
"""The hue step of the spare colours past :data:`SPARE_COLOURS`: a golden ratio of the circle, so
that no two of them are alike however many there are."""


def subject() -> str:
    """The catalogue name of the comparison's subject (the entry with ``subject``, SER): the method
    the report compares against every other. A catalogue without exactly one is a ConfigError."""
    found = [name for name, m in catalogue.METHODS.items() if m.subject]
    if len(found) != 1:
        raise ConfigError(f"the method catalogue must have exactly one subject (an entry with subject=True); "
                          f"it has {len(found)}: {', '.join(found) or 'none'}")
    return found[0]


BASELINE = subject()
"""The method the report compares against every other (the paper's subject; its Table I is SER's)."""


def method_order() -> tuple[str, ...]:
    """The report's order of the catalogue's methods: the subject first, then the catalogue's order."""
    return (BASELINE, *(name for name in catalogue.known() if name != BASELINE))


def label(method: str) -> str:
    """A method's name in tables and figures, its entry's ``label`` (``"ppo_lag"`` -> ``"PPO-Lag"``);
    a variant label (or an entry without one) is its own name."""
    entry = catalogue.known().get(method)
    return entry.label or method if entry is not None else method


def method_key(method: str, base: str | None = None) -> tuple[int, str, bool, str]:
    """Sort key of a method or variant label: the report's order of its base method (a name not in
    the catalogue after every catalogue method, by name), the base method's own label first, then
    its variants by name."""
    order = method_order()
    base = base or method
    i = order.index(base) if base in order else len(order)
    return (i, "" if i < len(order) else base, method != base, method)


def ordered_methods(frame: pd.DataFrame) -> list[str]:
    """The ``method`` labels of ``frame`` in report order (by ``base_method`` where the column exists)."""
    if frame.empty:
        return []
    if "base_method" in frame:
        bases = dict(zip(frame["method"].astype(str), frame["base_method"].astype(str)))
    else:
        bases = {str(m): str(m) for m in frame["method"].unique()}
    return sorted(bases, key=lambda m: method_key(m, bases[m]))


# ---------------------------------------------------------------------------------------------
# Colours


def spare_colour(k: int) -> str:
    """The ``k``-th colour (from 0) for a method whose entry names none: :data:`SPARE_COLOURS`, then
    hues :data:`GOLDEN` of the circle apart at one saturation and value (``#rrggbb``)."""
    if k < len(SPARE_COLOURS):
        return SPARE_COLOURS[k]
    r, g, b = colorsys.hsv_to_rgb(((k - len(SPARE_COLOURS)) * GOLDEN) % 1.0, 0.6, 0.8)
    return "#" + "".join(f"{round(255 * c):02x}" for c in (r, g, b))


def method_colours() -> dict[str, str]:
    """Every catalogue method's colour: its entry's ``colour``, or else the next
    :func:`spare_colour` that no entry names and no earlier method took, in report order; the
    same catalogue always gives the same colours, and no two methods share one."""
    entries = catalogue.known()
    taken = {m.colour for m in entries.values() if m.colour}
    out, k = {}, 0
    for name in method_order():
        own = entries[name].colour
        if not own:
            while spare_colour(k) in taken:
                k += 1
            own = spare_colour(k)
            taken.add(own)
        out[name] = own
    return out


def colour(method: str) -> str:
    """A method's colour in every figure (:func:`method_colours`); a variant label gets one of ten
    colours chosen by a checksum of the label (the same in every figure)."""
    own = method_colours().get(method)
    if own is not None:
        return own
    return _VARIANT_COLOURS[zlib.crc32(method.encode()) % len(_VARIANT_COLOURS)]


def line_style(method: str) -> str:
    """Solid for a catalogue method, dashed for a variant (so two lines never look alike)."""
    return "-" if method in catalogue.known() else "--"


# ---------------------------------------------------------------------------------------------
# Roles


def _having(role: Any) -> tuple[str, ...]:
    entries = catalogue.known()
    return tuple(name for name in method_order() if role(entries[name]))


def learners() -> tuple[str, ...]:
    """The methods that learn from their own episodes (entries with ``learns``), in report order:
    the runs whose training budgets and cumulative numbers the claims compare."""
    return _having(lambda m: m.learns)


def paper_baselines() -> tuple[str, ...]:
    """The methods the paper finds the subject to violate less often than (entries with
    ``paper_baseline``: UN, RP, PPO-Lag and CPO), in report order."""
    return _having(lambda m: m.paper_baseline)


def oracles() -> tuple[str, ...]:
    """The methods given the constraint's geometry (entries with ``oracle``), which claim (h) holds
    up against the learners: those that stand on fewer shared stages first (MPC on none, the CBF on
    the guide, the safety layer on the guide and the critic's data: the less of it learned, the
    earlier), then in report order."""
    return tuple(sorted(_having(lambda m: m.oracle), key=lambda name: len(catalogue.known()[name].stages)))


def unfiltered() -> tuple[str, ...]:
    """The methods with a policy that also acts alone (entries with ``unfiltered``), in report order."""
    return _having(lambda m: m.unfiltered)


__all__ = ["BASELINE", "GOLDEN", "SPARE_COLOURS", "colour", "label", "learners", "line_style", "method_colours",
           "method_key", "method_order", "oracles", "ordered_methods", "paper_baselines", "spare_colour", "subject",
           "unfiltered"]
