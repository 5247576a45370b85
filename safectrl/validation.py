"""The one validator of every config dataclass: the algorithms' configs (``rl/``, ``control/``)
and the experiments' method settings alike.

A config is a frozen dataclass whose fields say what they accept: the type (``int``, ``float``,
``bool``, ``str``, ``Literal[...]`` choices, ``X | None``, tuples, nested configs) and, as field
metadata, a numeric range:

- ``{"range": (lo, hi)}``: ``lo <= value <= hi`` (``None`` for an open end); :func:`in_range`
  writes it, and with ``open_lo`` / ``open_hi`` excludes an end (``0 < value``), stored as
  ``{"open": (open_lo, open_hi)}``;
- ``{"min_items": n}``: a tuple setting has at least ``n`` entries (the range applies to each).

:func:`check_fields` checks an instance's every field against that (a config deriving from
:class:`Checked` is checked when it is built); :func:`check_settings` builds an instance from a
mapping (a TOML table), as strictly. Either way a failure is a
:class:`~safectrl.errors.ConfigError` naming where (the file, or the class), the key, the value
and what was expected:

    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Demo(Checked):
    ...     tau: float = field(default=0.005, metadata=in_range(0.0, 1.0, open_lo=True))
    >>> Demo(tau=0.0)
    Traceback (most recent call last):
    ...
    safectrl.errors.ConfigError: Demo: key 'tau': value 0.0 is out of range; expected 0.0 < value <= 1.0

A setting that mirrors another config's field (an experiment setting passed on to an
algorithm's config, say) takes its default from there, in one place: :func:`mirror_field`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import math
import numbers
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from safectrl.errors import ConfigError

NONE = "none"
"""How ``None`` is written for a setting that may be ``None`` (TOML has no null)."""


# ---------------------------------------------------------------------------------------------
# Field metadata


def in_range(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False, open_hi: bool = False,
             **more: Any) -> dict[str, Any]:
    """Field metadata for ``lo <= value <= hi`` (``None``: no bound on that side); ``open_lo`` /
    ``open_hi`` make that end strict (``lo < value``). ``more``: other metadata (``min_items``)."""
    meta: dict[str, Any] = {"range": (lo, hi), **more}
    if open_lo or open_hi:
        meta["open"] = (open_lo, open_hi)
    return meta


POSITIVE = in_range(0.0, open_lo=True)
"""Field metadata of a number that must be ``> 0`` (a step size, a tolerance)."""


def default_of(owner: Any, name: str) -> Any:
    """The default of ``owner``'s setting ``name``: a dataclass field's default, or a keyword
    parameter's default of a class's constructor or a function (a filter's ``alpha``)."""
    if dataclasses.is_dataclass(owner):
        found = {f.name: f for f in dataclasses.fields(owner)}.get(name)
        if found is None or found.default is dataclasses.MISSING:
            raise TypeError(f"{owner.__name__}.{name} is not a field with a plain default")
        return found.default
    param = inspect.signature(owner).parameters.get(name)
    if param is None or param.default is inspect.Parameter.empty:
        raise TypeError(f"{getattr(owner, '__name__', owner)} has no parameter {name!r} with a default")
    return param.default


def mirror_field(owner: Any, name: str, *, metadata: Mapping[str, Any] | None = None) -> Any:
    """A dataclass field whose default is ``owner``'s setting ``name`` (:func:`default_of`), so
    that the default is written once, beside the algorithm or filter that uses it.
    ``metadata``: the field's own checks (a setting may be narrower than its algorithm allows);
    without it, the owner's field's checks.

    The field records where its default comes from, ``metadata["default_from"] = (owner, name)``;
    a test checks that every setting with the same name and default as its algorithm's says so."""
    if metadata is None:
        metadata = {}
        if dataclasses.is_dataclass(owner):
            metadata = {f.name: f for f in dataclasses.fields(owner)}[name].metadata
    meta = {k: v for k, v in metadata.items() if k != "default_from"}
    meta["default_from"] = (owner, name)
    return field(default=default_of(owner, name), metadata=meta)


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


def _range_text(lo: Any, hi: Any, open_lo: bool = False, open_hi: bool = False) -> str:
    low, high = "<" if open_lo else "<=", "<" if open_hi else "<="
    if lo is not None and hi is not None:
        return f"{lo} {low} value {high} {hi}"
    if lo is not None:
        return f"value {'>' if open_lo else '>='} {lo}"
    return f"value {high} {hi}"


def _outside(value: float, meta: Mapping[str, Any]) -> bool:
    lo, hi = meta.get("range", (None, None))
    open_lo, open_hi = meta.get("open", (False, False))
    below = lo is not None and (value <= lo if open_lo else value < lo)
    above = hi is not None and (value >= hi if open_hi else value > hi)
    return below or above


def closest(name: str, valid: list[str] | tuple[str, ...]) -> str | None:
    """The valid name closest to ``name`` (difflib), or None when nothing is close."""
    found = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    return found[0] if found else None


def _hint(name: str, valid: list[str] | tuple[str, ...]) -> str:
    near = closest(str(name), [str(v) for v in valid])
    return f"; did you mean {near!r}?" if near is not None else ""


# ---------------------------------------------------------------------------------------------
# Values


def _is_integer(raw: Any) -> bool:
    """An integer (numpy's too: a config built in code may be given one), never a bool."""
    return isinstance(raw, numbers.Integral) and not isinstance(raw, bool)


def _is_number(raw: Any) -> bool:
    """A real number (numpy's too), never a bool."""
    return isinstance(raw, numbers.Real) and not isinstance(raw, bool)


def check_value(tp: Any, raw: Any, *, key: str, source: str, meta: Mapping[str, Any] | None = None) -> Any:
    """``raw`` (a TOML value, or a config's field value) checked against the type ``tp`` and the
    field metadata ``meta``; returns the value converted (an int to float for a float field, a
    list to a tuple). A nested config's value is a table (a mapping) or already an instance."""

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
        in_range_errors = [e for e in errors if "out of range" in e or "one of" in e or "at least" in e]
        if len(in_range_errors) == 1:  # it had the right type, and the wrong value: say that
            raise ConfigError(in_range_errors[0])
        raise fail(f"expected {describe_type(tp)}, got {raw!r}")
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(raw, tp):  # an instance checked its own fields when it was built
            return raw
        if not isinstance(raw, Mapping):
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
        ok = _is_integer(raw) if tp is int else _is_number(raw)
        if not ok:
            extra = ""
            if tp is int and isinstance(raw, float) and math.isfinite(raw) and raw == int(raw):
                if _outside(int(raw), meta or {}):  # suggest only a value that would be accepted
                    lo, hi = (meta or {}).get("range", (None, None))
                    expected = _range_text(lo, hi, *(meta or {}).get("open", (False, False)))
                    extra = f" (and out of range: expected {expected})"
                else:
                    extra = f" (write {int(raw)} without a decimal point or exponent)"
            raise fail(f"expected {describe_type(tp)}, got {raw!r}{extra}")
        if not _is_integer(raw) and not math.isfinite(raw):
            raise fail(f"expected a finite number, got {raw!r}")
        meta = meta or {}
        if _outside(raw, meta):
            lo, hi = meta.get("range", (None, None))
            expected = _range_text(lo, hi, *meta.get("open", (False, False)))
            raise fail(f"value {raw!r} is out of range; expected {expected}")
        return tp(raw)
    if origin in (tuple, list):
        if not isinstance(raw, (list, tuple)):
            raise fail(f"expected {describe_type(tp)}, got {raw!r}")
        least = (meta or {}).get("min_items")
        if least is not None and len(raw) < least:
            raise fail(f"expected at least {least} entr{'y' if least == 1 else 'ies'}, got {raw!r}")
        args = typing.get_args(tp)
        if args and (args[-1] is not Ellipsis or len(args) != 2) and origin is tuple:
            if len(raw) != len(args):
                raise fail(f"expected {describe_type(tp)}, got {len(raw)} entries: {raw!r}")
            items = [check_value(a, x, key=f"{key}[{i}]", source=source, meta=meta)
                     for i, (a, x) in enumerate(zip(args, raw))]
        else:
            inner = args[0] if args else Any
            items = [x if inner is Any else check_value(inner, x, key=f"{key}[{i}]", source=source, meta=meta)
                     for i, x in enumerate(raw)]
        return tuple(items) if origin is tuple else items
    if tp is Any:
        return raw
    raise fail(f"unsupported setting type {tp!r} (a bug in the config class)")


# ---------------------------------------------------------------------------------------------
# Config classes and instances


@functools.cache
def _resolved_fields(cls: type) -> tuple[tuple[str, Any, dataclasses.Field[Any]], ...]:
    hints = typing.get_type_hints(cls, include_extras=False)
    return tuple((f.name, hints[f.name], f) for f in dataclasses.fields(cls) if f.init)


def field_types(cls: Any) -> dict[str, tuple[Any, dataclasses.Field[Any]]]:
    """A config class's fields: name -> (resolved type, field)."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass")
    return {name: (tp, f) for name, tp, f in _resolved_fields(cls)}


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


def check_fields(cfg: Any) -> None:
    """Every field of a config instance against its type and metadata (a ConfigError naming the
    class, the field, the value and what was expected)."""
    name = type(cfg).__name__
    for key, (tp, f) in field_types(type(cfg)).items():
        check_value(tp, getattr(cfg, key), key=key, source=name, meta=f.metadata)


@dataclass(frozen=True)
class Checked:
    """Base of a frozen config dataclass that checks its fields when it is built
    (:func:`check_fields`); a subclass with a check across fields calls ``super().__post_init__()``
    first."""

    def __post_init__(self) -> None:
        check_fields(self)


__all__ = ["NONE", "POSITIVE", "Checked", "check_fields", "check_key", "check_settings", "check_value", "closest",
           "default_of", "describe_type", "field_types", "in_range", "is_sequence_type", "is_table_type",
           "mirror_field"]
