"""Settings from experiment files: strict validation against a frozen config dataclass (the one
validator of :mod:`safectrl.validation`, which the algorithms' configs use too), ``--set``
overrides, and sweeps (the runs one table of settings makes: :func:`expand`).

A method's settings (and the :class:`~safectrl.experiments.spec.Budget`) are a frozen dataclass:
every field has a default and a docstring; a numeric range is field metadata
``{"range": (lo, hi)}`` (inclusive, ``None`` for an open end; :func:`safectrl.validation.in_range`
for a strict end) and a choice is a ``Literal`` type. :func:`check_settings` turns a mapping (a
TOML table, say) into an instance of such a class, as strictly as task files are loaded: an
unknown key, a wrong type, an out-of-range value or a value that is not one of the choices is a
:class:`~safectrl.errors.ConfigError` that names the file, the key, what was expected and the
closest valid key.

    >>> from dataclasses import dataclass, field
    >>> @dataclass(frozen=True)
    ... class Demo:
    ...     xi: float = field(default=0.1, metadata={"range": (0.0, 1.0)})
    >>> check_settings(Demo, {"xi": 1}, source="my.toml", section="methods.demo")
    Demo(xi=1.0)
    >>> check_settings(Demo, {"xj": 0.2}, source="my.toml", section="methods.demo")
    Traceback (most recent call last):
    ...
    safectrl.errors.ConfigError: my.toml: key 'methods.demo.xj': unknown key; did you mean 'xi'? (valid keys here: xi)

Types understood: ``int``, ``float`` (an integer is accepted), ``bool`` (never an integer),
``str``, ``Literal[...]``, ``X | None`` (``None`` is written ``"none"``: TOML has no null),
unions of these, ``tuple[X, ...]`` and fixed-length tuples (a TOML list), and nested frozen
dataclasses (a sub-table).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

from safectrl.errors import ConfigError
from safectrl.validation import (  # check_key and closest: for the experiment-file loader, which reads them here
    check_settings, check_value, field_types, is_sequence_type, is_table_type,
)

# ---------------------------------------------------------------------------------------------
# What a run records


def settings_dict(instance: Any) -> dict[str, Any]:
    """A config instance as plain data (tuples as lists): what a run records."""
    def plain(v: Any) -> Any:
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(instance))


# ---------------------------------------------------------------------------------------------
# --set TARGET.KEY=VALUE


@dataclass(frozen=True)
class Override:
    """One command-line override: ``target`` is ``budget``, ``experiment``, a method or a variant
    label; ``key`` the setting; ``value`` already parsed; ``text`` how it was given (messages)."""

    target: str
    key: str
    value: Any
    text: str


_BARE = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*")
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")


def parse_value(text: str, *, source: str) -> Any:
    """A command-line value read as a TOML value (``0.05``, ``true``, ``"guide"``, ``[64, 64]``),
    or, when it is a bare word such as ``guide`` (the shell strips the quotes), that string.
    Never ``eval``."""
    if "\n" in text or "\r" in text or not text.strip():
        raise ConfigError(f"{source}: expected one value (a number, true or false, a string or a list like [64, 64])")
    try:
        parsed = tomllib.loads(f"value = {text}")
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        if _BARE.fullmatch(text.strip()):
            return text.strip()
        raise ConfigError(f"{source}: {text!r} is not a value: write a number (0.05), true or false, a string "
                          f"(guide, or \"guide\") or a list ([64, 64])") from None
    if set(parsed) != {"value"}:
        raise ConfigError(f"{source}: expected one value, got {text!r}")
    return parsed["value"]


def parse_override(text: str) -> Override:
    """``"ser.xi=0.05"`` -> ``Override("ser", "xi", 0.05, "--set ser.xi=0.05")``."""
    source = f"--set {text}"
    left, sep, right = text.partition("=")
    target, dot, key = left.strip().partition(".")
    if not sep or not dot or not _NAME.fullmatch(target) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
        raise ConfigError(f"{source}: expected METHOD.KEY=VALUE, LABEL.KEY=VALUE or budget.KEY=VALUE "
                          f"(for example --set ser.xi=0.05 or --set budget.hidden=64)")
    return Override(target, key, parse_value(right.strip(), source=source), source)


def apply_override(tables: Mapping[str, Any], override: Override | str) -> dict[str, Any]:
    """A copy of an experiment file's parsed tables with one override written in, as if the file
    said it: ``budget.K`` into ``[budget]``, ``experiment.K`` into ``[experiment]``, a variant's
    label into ``[variants.LABEL]``, anything else into ``[methods.TARGET]``. The value is not
    validated here (:func:`~safectrl.experiments.experiment.load_experiment` does that)."""
    ov = parse_override(override) if isinstance(override, str) else override
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in tables.items()}
    if ov.target in ("budget", "experiment"):
        path = (ov.target,)
    elif isinstance(out.get("variants"), dict) and ov.target in out["variants"]:
        path = ("variants", ov.target)
    else:
        path = ("methods", ov.target)
    node = out
    for part in path:
        child = node.get(part)
        child = dict(child) if isinstance(child, dict) else {}
        node[part] = child
        node = child
    node[ov.key] = ov.value
    return out


# ---------------------------------------------------------------------------------------------
# Sweeps: the runs of one table of settings


class Run(NamedTuple):
    """One column of the grid: a label, its catalogue method, its settings and, for a sweep's
    variant, ``{"setting": name, "value": v}``."""

    label: str
    method: str
    settings: Any
    sweep: dict[str, Any] | None = None


def is_sweep(tp: Any, value: Any) -> bool:
    """Whether ``value`` given for a setting of type ``tp`` is a sweep: a list for a scalar
    setting, a list of lists for a setting whose value is a list."""
    if not isinstance(value, list):
        return False
    if is_sequence_type(tp):
        return bool(value) and all(isinstance(v, list) for v in value)
    return True


def value_text(value: Any) -> str:
    """A swept value as it appears in a label: ``0.05``, ``true``, ``guide``, ``64x64``."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, (list, tuple)):
        text = "x".join(value_text(v) for v in value)
    elif value is None:
        text = "none"
    else:
        text = repr(value) if isinstance(value, float) else str(value)
    return re.sub(r"[^A-Za-z0-9_.\-]", "-", text)


def sweep_label(label: str, setting: str, value: Any) -> str:
    """The label of a sweep's variant: ``ser`` swept over ``xi`` at 0.05 is ``ser_xi0.05``."""
    return f"{label}_{setting}{value_text(value)}"


def expand(label: str, method: str, cls: Any, table: Mapping[str, Any], *, source: str, section: str,
           origin: Mapping[tuple[str, str], str] | None = None) -> list[Run]:
    """The runs of one table: one run, or one per value of its swept setting."""
    origin = origin or {}
    types_ = field_types(cls)
    swept = []
    for key, value in table.items():
        if key not in types_ or not isinstance(value, list):
            continue
        tp, f = types_[key]
        where = origin.get((section, key), source)
        if is_table_type(tp) or f.metadata.get("sweep") is False:
            raise ConfigError(f"{where}: key '{section}.{key}': this setting cannot be swept; give one value")
        if is_sequence_type(tp) and any(isinstance(v, list) for v in value) and not is_sweep(tp, value):
            raise ConfigError(f"{where}: key '{section}.{key}': mixes lists and single values; write one list "
                              f"([64, 64]) for one value, or a list of lists ([[64, 64], [256, 256]]) to sweep it")
        if is_sweep(tp, value):
            swept.append(key)
    if not swept:
        return [Run(label, method, check_settings(cls, table, source=source, section=section))]
    if len(swept) > 1:
        raise ConfigError(f"{source}: keys {', '.join(f'{section}.{k}' for k in swept)}: a table sweeps one setting; "
                          f"give the others one value, or write one [variants.<label>] table per value of the others")
    key = swept[0]
    tp, f = types_[key]
    where = origin.get((section, key), source)
    values = table[key]
    if not values:
        raise ConfigError(f"{where}: key '{section}.{key}': an empty list sweeps nothing; give at least one value")
    rest = {k: v for k, v in table.items() if k != key}
    runs, seen = [], {}
    for i, raw in enumerate(values):
        value = check_value(tp, raw, key=f"{section}.{key}[{i}]", source=where, meta=f.metadata)
        if repr(value) in seen:
            raise ConfigError(f"{where}: key '{section}.{key}': the value {raw!r} is listed twice "
                              f"(entries {seen[repr(value)]} and {i})")
        seen[repr(value)] = i
        settings = check_settings(cls, {**rest, key: raw}, source=source, section=section)
        plain = list(value) if isinstance(value, tuple) else value
        runs.append(Run(sweep_label(label, key, value), method, settings, {"setting": key, "value": plain}))
    return runs


__all__ = ["Override", "Run", "apply_override", "expand", "is_sweep", "parse_override", "parse_value", "settings_dict",
           "sweep_label", "value_text"]
