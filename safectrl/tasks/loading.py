"""Task files loaded strictly into :class:`~safectrl.tasks.spec.TaskSpec`.

Validation is strict: an unknown key, a wrong type or an out-of-range value raises
:class:`~safectrl.errors.TaskError` naming the file, the key and what was expected. So does a
task that makes no sense as a whole (a target inside a constraint or at the start, a target
radius out of proportion to the workspace, a step that can jump over a constraint, an episode too
short to reach the target, a tissue inside the vessel, a ``[grasp]`` table in a planar task, a
name gymnasium cannot register: :mod:`~safectrl.tasks.checks`) and a file that is not UTF-8 TOML.

    >>> from safectrl import tasks
    >>> spec = tasks.load("circumnavigation")
    >>> spec.dim, spec.episode.horizon
    (2, 3000)
"""

from __future__ import annotations

import dataclasses
import difflib
import sys
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from safectrl._paths import tasks_dir
from safectrl.errors import TaskError
from safectrl.tasks.checks import short, validate_geometry
from safectrl.validation import describe_type
from safectrl.tasks.spec import (
    EMBODIMENTS, ConstraintSpec, Dynamics, EmbodimentMap, Episode, Evaluation, Grasp, Reward, Start, Target, TaskSpec,
    Workspace, bounds,
)


def _type_name(tp: Any) -> str:
    """How a task file's field type reads in a message: the validator's words
    (:func:`safectrl.validation.describe_type`), a point or a size being "a list of numbers"."""
    return "a list of numbers" if typing.get_origin(tp) is tuple else describe_type(tp)


class _Loader:
    def __init__(self, source: str, dim: int) -> None:
        self.source = source
        self.dim = dim

    def fail(self, key: str, problem: str) -> TaskError:
        return TaskError(f"{self.source}: key '{key}': {problem}")

    def value(self, tp: Any, raw: Any, key: str, meta: Any) -> Any:
        origin = typing.get_origin(tp)
        if origin in (types.UnionType, typing.Union):  # Optional[X]
            (inner,) = [a for a in typing.get_args(tp) if a is not type(None)]
            return self.value(inner, raw, key, meta)
        if dataclasses.is_dataclass(tp):
            if not isinstance(raw, dict):
                raise self.fail(key, f"expected a table, got {type(raw).__name__}")
            return self.table(tp, raw, key)
        if origin is Literal:
            if not isinstance(raw, str) or raw not in typing.get_args(tp):
                raise self.fail(key, f"expected {_type_name(tp)}, got {short(raw)}")
            return raw
        if tp is bool:
            if not isinstance(raw, bool):
                raise self.fail(key, f"expected true or false, got {short(raw)}")
            return raw
        if tp is str:
            if not isinstance(raw, str):
                raise self.fail(key, f"expected a string, got {short(raw)}")
            return raw
        if tp in (int, float):
            ok = isinstance(raw, int) if tp is int else isinstance(raw, (int, float))
            if isinstance(raw, bool) or not ok:
                raise self.fail(key, f"expected {_type_name(tp)}, got {short(raw)}")
            self.check_range(self.number(raw, key), key, meta)
            return tp(raw)
        if origin is tuple:
            if not isinstance(raw, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                    for x in raw):
                raise self.fail(key, f"expected a list of numbers, got {short(raw)}")
            want = self.dim if (meta or {}).get("length") == "dim" else None
            args = typing.get_args(tp)
            if args and args[-1] is not Ellipsis:
                want = len(args)
            if want is not None and len(raw) != want:
                raise self.fail(key, f"expected a list of {want} numbers, got {len(raw)}")
            numbers = tuple(self.number(x, key) for x in raw)
            for x in numbers:
                self.check_range(x, key, meta)
            return numbers
        if origin is dict:
            _, val_tp = typing.get_args(tp)
            if not isinstance(raw, dict):
                raise self.fail(key, f"expected a table, got {short(raw)}")
            return {k: self.value(val_tp, v, f"{key}.{k}", None) for k, v in raw.items()}
        raise self.fail(key, f"unsupported field type {tp}")  # a bug in the schema

    def number(self, raw: float, key: str) -> float:
        """``raw`` as a float; an integer too large for one is refused."""
        try:
            return float(raw)
        except OverflowError:
            raise self.fail(key, f"{short(raw)} is too large a number; expected a finite number") from None

    def check_range(self, x: float, key: str, meta: Any) -> None:
        if not np.isfinite(x):
            raise self.fail(key, f"expected a finite number, got {x}")
        lo, hi = (meta or {}).get("min"), (meta or {}).get("max")
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            raise self.fail(key, f"value {x} is out of range; expected {lo} <= value <= {hi}")

    def table(self, cls: Any, raw: dict[str, Any], prefix: str) -> Any:
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
        unknown = sorted(set(raw) - set(fields))
        if unknown:
            key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
            close = difflib.get_close_matches(unknown[0], list(fields), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise self.fail(key, f"unknown key{hint} (valid keys here: {', '.join(sorted(fields))})")
        kwargs = {}
        for name, f in fields.items():
            key = f"{prefix}.{name}" if prefix else name
            if name not in raw:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise self.fail(key, f"missing; expected {_type_name(hints[name])}")
                continue
            kwargs[name] = self.value(hints[name], raw[name], key, f.metadata)
        return cls(**kwargs)


def _validate(spec: TaskSpec, loader: _Loader) -> None:
    """The checks of the task as a whole (:mod:`safectrl.tasks.checks`), then the embodiments."""
    fail = loader.fail
    validate_geometry(spec, fail)
    for name in spec.embodiments:
        if name not in EMBODIMENTS:
            raise fail(f"embodiments.{name}", f"unknown embodiment; expected one of {', '.join(EMBODIMENTS)}")
        if name != "point" and spec.dim == 2 and name != "psm":
            raise fail(f"embodiments.{name}", "planar tasks run on 'point' or 'psm'")
    if spec.default_embodiment not in spec.embodiments:
        raise fail("default_embodiment", f"{short(spec.default_embodiment)} has no [embodiments.<name>] table; "
                                         f"declared: {', '.join(spec.embodiments) or 'none'}")


def builtin_names() -> list[str]:
    """Names of the task files shipped with safectrl."""
    return sorted(p.stem for p in tasks_dir().glob("*.toml"))


def resolve(name_or_path: str | Path) -> Path:
    """A task name (``"navigation"``) or a path to a TOML file, as a path that exists."""
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_file():
            what = ("is a directory, not a task file" if path.is_dir() else
                    "is not a regular file" if path.exists() else "does not exist")
            raise TaskError(f"task file '{path}' {what}; give a path to a .toml file or one of: "
                            f"{', '.join(builtin_names())}")
        return path
    path = tasks_dir() / f"{text}.toml"
    if not path.is_file():
        names = builtin_names()
        close = difflib.get_close_matches(text, names, n=3)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise TaskError(f"unknown task {text!r}.{hint} Valid tasks: {', '.join(names)}; "
                        "or give a path to a .toml file.")
    return path


def load(name_or_path: str | Path) -> TaskSpec:
    """Load and validate a task by built-in name or by path to a TOML file."""
    path = resolve(name_or_path)
    source = str(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TaskError(f"{source}: cannot be read ({exc.strerror or exc}); give a readable .toml file") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TaskError(f"{source}: not a UTF-8 text file (byte {exc.start} is {data[exc.start:exc.start + 1]!r}); "
                        "a task file is UTF-8 TOML") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise TaskError(f"{source}: not valid TOML: arrays or tables nested too deeply to read") from None
    except ValueError:  # an integer of more digits than Python converts (sys.get_int_max_str_digits)
        raise TaskError(f"{source}: not valid TOML: an integer has more than {sys.get_int_max_str_digits()} "
                        "digits; no setting needs a number that large") from None
    return from_dict(raw, source=source)


def from_dict(raw: dict[str, Any], source: str = "<dict>") -> TaskSpec:
    """Validate a task given as a dictionary (the parsed TOML)."""
    dim = raw.get("dim")
    if not isinstance(dim, int) or isinstance(dim, bool) or dim not in (2, 3):
        raise TaskError(f"{source}: key 'dim': expected 2 or 3, got {short(dim)}")
    loader = _Loader(source, dim)
    raw = dict(raw)
    constraints_raw = raw.pop("constraints", None)
    if not isinstance(constraints_raw, list) or not constraints_raw:
        raise loader.fail("constraints", "expected at least one [[constraints]] table")
    constraints = tuple(
        loader.value(ConstraintSpec, c, f"constraints[{i}]", None) for i, c in enumerate(constraints_raw)
    )
    top = loader.table(_TopLevel, raw, "")
    fields = {f.name: getattr(top, f.name) for f in dataclasses.fields(top)}
    spec = TaskSpec(**fields, constraints=constraints, source=source)
    _validate(spec, loader)
    return spec


@dataclass(frozen=True)
class _TopLevel:
    """TaskSpec without the constraints (validated separately as an array of tables)."""

    name: str
    description: str
    dim: int = field(metadata=bounds(2, 3))
    workspace: Workspace
    dynamics: Dynamics
    start: Start
    target: Target
    reward: Reward
    episode: Episode
    embodiments: dict[str, EmbodimentMap]
    default_embodiment: str
    grasp: Grasp | None = None
    evaluation: Evaluation = Evaluation()
    notes: str = ""
