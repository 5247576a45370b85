"""Strict validation of settings against a frozen config dataclass, ``--set`` overrides, and
sweeps (the runs one table of settings makes: :func:`expand`).

A method's settings (and the :class:`~safectrl.experiments.spec.Budget`) are a frozen dataclass:
every field has a default and a docstring; a numeric range is field metadata
``{"range": (lo, hi)}`` (inclusive, ``None`` for an open end) and a choice is a ``Literal``
type. :func:`check_settings` turns a mapping (a TOML table, say) into an instance of such a
class, as strictly as task files are loaded: an unknown key, a wrong type, an out-of-range value
or a value that is not one of the choices is a :class:`~safectrl.errors.ConfigError` that names
the file, the key, what was expected and the closest valid key.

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
import difflib
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal, Mapping, NamedTuple

from safectrl.errors import ConfigError

NONE = "none"
"""How ``None`` is written for a setting that may be ``None`` (TOML has no null)."""


# ---------------------------------------------------------------------------------------------
# Types, described for messages


def _is_optional(tp: Any) -> bool:
    return type(None) in _alternatives(tp)


def _alternatives(tp: Any) -> tuple[Any, ...]:
    if typing.get_origin(tp) in (types.UnionType, typing.Union):
        return typing.get_args(tp)
    return (tp,)


def is_sequence_type(tp: Any) -> bool:
    """Whether a setting's value is itself a list (``tuple[int, ...]``): such a setting is swept
    by a list of lists, not by a plain list."""
    return any(typing.get_origin(a) in (tuple, list) for a in _alternatives(tp))


def is_table_type(tp: Any) -> bool:
    """Whether a setting is a nested config (a sub-table)."""
    return any(dataclasses.is_dataclass(a) for a in _alternatives(tp))


def describe_type(tp: Any) -> str:
    """``float`` -> ``a number``; ``Literal["a", "b"]`` -> ``one of 'a', 'b'`` (for messages)."""
    alts = [a for a in _alternatives(tp) if a is not type(None)]
    if len(alts) > 1 or _is_optional(tp):
        text = " or ".join(describe_type(a) for a in alts)
        return text + (f" or {NONE!r}" if _is_optional(tp) else "")
    (tp,) = alts
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if args and args[-1] is not Ellipsis and origin is tuple:
            return f"a list of {len(args)} ({', '.join(describe_type(a) for a in args)})"
        inner = describe_type(args[0]) if args else "values"
        return f"a list (each {inner})"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


def _range_text(lo: Any, hi: Any) -> str:
    if lo is not None and hi is not None:
        return f"{lo} <= value <= {hi}"
    return f"value >= {lo}" if lo is not None else f"value <= {hi}"


def closest(name: str, valid: list[str] | tuple[str, ...]) -> str | None:
    """The valid name closest to ``name`` (difflib), or None when nothing is close."""
    found = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    return found[0] if found else None


def _hint(name: str, valid: list[str] | tuple[str, ...]) -> str:
    near = closest(str(name), [str(v) for v in valid])
    return f"; did you mean {near!r}?" if near is not None else ""


# ---------------------------------------------------------------------------------------------
# Values


class _Mismatch(Exception):
    """A value does not fit one alternative of a union (internal: the caller reports)."""


def check_value(tp: Any, raw: Any, *, key: str, source: str, meta: Mapping[str, Any] | None = None) -> Any:
    """``raw`` (a TOML value) checked against the type ``tp`` and the field metadata ``meta``;
    returns the value converted (an int to float for a float field, a list to a tuple)."""

    def fail(problem: str) -> ConfigError:
        return ConfigError(f"{source}: key '{key}': {problem}")

    alts = _alternatives(tp)
    if len(alts) > 1:
        if type(None) in alts and (raw is None or raw == NONE):
            return None
        errors = []
        for alt in alts:
            if alt is type(None):
                continue
            try:
                return check_value(alt, raw, key=key, source=source, meta=meta)
            except ConfigError as exc:
                errors.append(str(exc))
        in_range = [e for e in errors if "out of range" in e or "one of" in e]
        if len(in_range) == 1:  # it had the right type, and the wrong value: say that
            raise ConfigError(in_range[0])
        raise fail(f"expected {describe_type(tp)}, got {raw!r}")
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(raw, dict):
            raise fail(f"expected a table, got {raw!r}")
        return check_settings(tp, raw, source=source, section=key)
    if origin is Literal:
        choices = typing.get_args(tp)
        if isinstance(raw, bool) or raw not in choices or type(raw) not in {type(c) for c in choices}:
            raise fail(f"expected {describe_type(tp)}, got {raw!r}{_hint(str(raw), [str(c) for c in choices])}")
        return raw
    if tp is bool:
        if not isinstance(raw, bool):
            raise fail(f"expected true or false, got {raw!r}")
        return raw
    if tp is str:
        if not isinstance(raw, str):
            raise fail(f"expected a string, got {raw!r}")
        return raw
    if tp in (int, float):
        ok = isinstance(raw, int) if tp is int else isinstance(raw, (int, float))
        if isinstance(raw, bool) or not ok:
            extra = ""
            if tp is int and isinstance(raw, float) and math.isfinite(raw) and raw == int(raw):
                extra = f" (write {int(raw)} without a decimal point or exponent)"
            raise fail(f"expected {describe_type(tp)}, got {raw!r}{extra}")
        if isinstance(raw, float) and not math.isfinite(raw):
            raise fail(f"expected a finite number, got {raw!r}")
        lo, hi = (meta or {}).get("range", (None, None))
        if (lo is not None and raw < lo) or (hi is not None and raw > hi):
            raise fail(f"value {raw!r} is out of range; expected {_range_text(lo, hi)}")
        return tp(raw)
    if origin in (tuple, list):
        if not isinstance(raw, (list, tuple)):
            raise fail(f"expected {describe_type(tp)}, got {raw!r}")
        args = typing.get_args(tp)
        if args and (args[-1] is not Ellipsis or len(args) != 2) and origin is tuple:
            if len(raw) != len(args):
                raise fail(f"expected {describe_type(tp)}, got {len(raw)} entries: {raw!r}")
            items = [check_value(a, x, key=f"{key}[{i}]", source=source, meta=meta) for i, (a, x) in enumerate(zip(args, raw))]
        else:
            inner = args[0] if args else Any
            items = [x if inner is Any else check_value(inner, x, key=f"{key}[{i}]", source=source, meta=meta)
                     for i, x in enumerate(raw)]
        return tuple(items) if origin is tuple else items
    if tp is Any:
        return raw
    raise fail(f"unsupported setting type {tp!r} (a bug in the config class)")


# ---------------------------------------------------------------------------------------------
# Tables


def field_types(cls: Any) -> dict[str, tuple[Any, dataclasses.Field[Any]]]:
    """A config class's fields: name -> (resolved type, field)."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls, include_extras=False)
    return {f.name: (hints[f.name], f) for f in dataclasses.fields(cls) if f.init}


def check_key(cls: Any, name: str, *, source: str, section: str) -> tuple[Any, dataclasses.Field[Any]]:
    """The type and field of setting ``name`` of ``cls``; an unknown name is a ConfigError that
    names the closest valid one."""
    fields = field_types(cls)
    if name not in fields:
        where = f"{section}.{name}" if section else name
        raise ConfigError(f"{source}: key '{where}': unknown key{_hint(name, list(fields))} "
                          f"(valid keys here: {', '.join(fields) or 'none'})")
    return fields[name]


def check_settings(cls: Any, raw: Mapping[str, Any] | None, *, source: str, section: str) -> Any:
    """An instance of the frozen config dataclass ``cls`` from ``raw`` (keys it does not give
    keep their defaults), validated strictly; a ConfigError names ``source``, the key as
    ``section.key``, what was expected and, for an unknown key, the closest valid one."""
    raw = {} if raw is None else raw
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{source}: key '{section}': expected a table of settings, got {raw!r}")
    fields = field_types(cls)
    kwargs = {}
    for name, value in raw.items():
        tp, f = check_key(cls, str(name), source=source, section=section)
        key = f"{section}.{name}" if section else str(name)
        kwargs[name] = check_value(tp, value, key=key, source=source, meta=f.metadata)
    for name, (tp, f) in fields.items():
        if name not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{source}: key '{section}.{name}': missing; expected {describe_type(tp)}")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:  # a check of the class itself (__post_init__)
        raise ConfigError(f"{source}: [{section}]: {exc}") from None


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


__all__ = ["NONE", "Override", "Run", "apply_override", "check_key", "check_settings", "check_value", "closest",
           "describe_type", "expand", "field_types", "is_sequence_type", "is_sweep", "is_table_type", "parse_override",
           "parse_value", "settings_dict", "sweep_label", "value_text"]
