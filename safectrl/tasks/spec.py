"""Tasks as data: one TOML file per task, loaded strictly into frozen dataclasses.

A task file describes geometry, reward, horizon, termination and randomisation in *task units*
(a normalised workspace, ``[-1, 1]^dim`` for the built-in tasks) and, per embodiment, how task
units map into the robot's frame (``origin`` and ``scale``, metres per unit).

Validation is strict: an unknown key, a wrong type or an out-of-range value raises
:class:`~safectrl.errors.TaskError` naming the file, the key and what was expected. So does a
task that makes no sense as a whole (a target inside a constraint or at the start, a target
radius out of proportion to the workspace, a step that can jump over a constraint, an episode too
short to reach the target, a tissue inside the vessel, a ``[grasp]`` table in a planar task, a
name gymnasium cannot register) and a file that is not UTF-8 TOML.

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
from safectrl.tasks.geometry import ConstraintSet, Shape

Vector = tuple[float, ...]

EMBODIMENTS = ("point", "psm", "ur5", "panda")
"""Embodiments a task may declare: a bare tool-tip body, the dVRK PSM, or an example-robot-data arm."""

BOUND = 1e4
"""Largest magnitude of a coordinate in task units (workspace bounds, points, constraint centres)."""


def _rng(lo: float | None = None, hi: float | None = None, *, length: str | None = None) -> Any:
    """Field metadata: inclusive numeric bounds and, for vectors, a required length."""
    return {"min": lo, "max": hi, "length": length}


@dataclass(frozen=True)
class Workspace:
    """The box the tool tip may move in, in task units."""

    low: Vector = field(metadata=_rng(-BOUND, BOUND, length="dim"))
    """Lower corner (task units, each entry within +-1e4)."""
    high: Vector = field(metadata=_rng(-BOUND, BOUND, length="dim"))
    """Upper corner (task units); every entry larger than ``low``'s."""


@dataclass(frozen=True)
class Dynamics:
    """How an action becomes motion."""

    max_step: float = field(metadata=_rng(1e-6, 1.0))
    """Tool-tip displacement per control step at full action (task units)."""
    control_dt: float = field(default=0.02, metadata=_rng(1e-4, 1.0))
    """Seconds of simulated time per control step."""
    sim_dt: float = field(default=0.004, metadata=_rng(1e-5, 0.005))
    """MuJoCo time step for robot embodiments and grasp tasks (the planar point uses one step per
    control step). At most 0.005 s: the arms' joint servos (120 rad/s) oscillate at 0.01 s
    (measured on the PSM and the Panda); at most 1000 steps per control step."""


@dataclass(frozen=True)
class Start:
    position: Vector = field(metadata=_rng(-BOUND, BOUND, length="dim"))
    noise: float = field(default=0.0, metadata=_rng(0.0, 1.0))
    """Half-width of uniform noise added to the start at reset."""


@dataclass(frozen=True)
class Target:
    position: Vector = field(metadata=_rng(-BOUND, BOUND, length="dim"))
    radius: float = field(metadata=_rng(1e-6, 10.0))
    random_margin: float = field(default=0.1, metadata=_rng(0.0, 10.0))
    """With ``randomize_target=True``: minimum clearance of a drawn target from every constraint."""


RewardMode = Literal["sparse", "shaped", "dense", "geodesic"]
REWARD_MODES: tuple[str, ...] = ("sparse", "shaped", "dense", "geodesic")


@dataclass(frozen=True)
class Reward:
    mode: RewardMode
    """``sparse``: only the success bonus (the paper); ``shaped``: plus potential-based shaping
    ``shaping_scale * (d_prev - d_now)``; ``dense``: minus ``distance_weight * d`` each step;
    ``geodesic``: as ``shaped`` with ``d`` the distance around the constraints (the shortest path
    that stays out of them, :class:`~safectrl.tasks.geodesic.GeodesicField`; two-dimensional
    tasks without a grasp)."""
    success_bonus: float = field(default=50.0, metadata=_rng(0.0, 1e6))
    shaping_scale: float = field(default=10.0, metadata=_rng(0.0, 1e6))
    distance_weight: float = field(default=0.0, metadata=_rng(0.0, 1e6))
    reach_bonus: float = field(default=0.0, metadata=_rng(0.0, 1e6))
    """Grasp tasks: the bonus at reaching (grasping) the tissue."""


@dataclass(frozen=True)
class Episode:
    horizon: int = field(metadata=_rng(1, 10_000_000))
    terminate_on_violation: bool = True
    terminate_on_success: bool = True


@dataclass(frozen=True)
class ConstraintSpec:
    """One constraint region: ``kind`` is ``ball``, ``box`` or ``capsule``."""

    kind: Literal["ball", "box", "capsule"]
    name: str = "constraint"
    center: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    radius: float = field(default=0.0, metadata=_rng(0.0, 10.0))
    half_extents: Vector = field(default=(), metadata=_rng(0.0, 10.0, length="dim"))
    a: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    b: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))


@dataclass(frozen=True)
class Grasp:
    """Grasp-and-retract: reach the tissue, grasp it, bring it to the target."""

    tissue_position: Vector = field(metadata=_rng(-BOUND, BOUND, length="dim"))
    tissue_half_size: Vector = field(metadata=_rng(1e-4, 1.0, length="dim"))
    grasp_radius: float = field(metadata=_rng(1e-4, 1.0))
    tissue_low: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    """With ``randomize_target=True``: the tissue is drawn uniformly in [tissue_low, tissue_high]."""
    tissue_high: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    floor: float = field(default=-1.0, metadata=_rng(-10.0, 10.0))
    """Height of the tissue bed (last coordinate)."""


@dataclass(frozen=True)
class Evaluation:
    """Where evaluation episodes start: a region drawn from once per task, so that every method
    and seed is evaluated from the same set of start states (common random numbers), and a
    deterministic controller's episodes are samples, not one episode repeated
    (:func:`~safectrl.tasks.starts.episode_starts`). Without the table, the region is the
    start's own noise box (a single point when ``start.noise`` is 0)."""

    start_low: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    """Lower corner of the box evaluation starts are drawn in (task units); with ``start_high``."""
    start_high: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    """Upper corner of that box (task units)."""
    target_low: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    """Lower corner of a box evaluation targets are drawn in (task units; not for grasp tasks);
    without it every evaluation episode has the task's own target."""
    target_high: Vector = field(default=(), metadata=_rng(-BOUND, BOUND, length="dim"))
    """Upper corner of that box (task units)."""
    clearance: float = field(default=0.05, metadata=_rng(0.0, 10.0))
    """A drawn start (and target) lies at least this far outside every constraint region."""
    seed: int = field(default=0, metadata=_rng(0, 2**32 - 1))
    """Seed of the draw: one set per task, whatever the run's seed."""


@dataclass(frozen=True)
class EmbodimentMap:
    """Where the task lives in a robot's frame: ``robot = origin + scale * task``."""

    origin: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=_rng(-100.0, 100.0))
    """Where the task's origin sits in the robot's frame (metres)."""
    scale: float = field(default=1.0, metadata=_rng(1e-6, 100.0))
    """Metres per task unit."""


@dataclass(frozen=True)
class TaskSpec:
    """A validated task. Build with :func:`load`."""

    name: str
    description: str
    dim: int = field(metadata=_rng(2, 3))
    workspace: Workspace
    dynamics: Dynamics
    start: Start
    target: Target
    reward: Reward
    episode: Episode
    constraints: tuple[ConstraintSpec, ...]
    embodiments: dict[str, EmbodimentMap]
    default_embodiment: str
    grasp: Grasp | None = None
    evaluation: Evaluation = Evaluation()
    notes: str = ""
    source: str = "<built-in>"

    def constraint_set(self) -> ConstraintSet:
        """The analytic constraint of this task (numpy and CasADi, one definition)."""
        shapes = [Shape(**{f.name: getattr(c, f.name) for f in dataclasses.fields(c)}) for c in self.constraints]
        return ConstraintSet(shapes, self.dim)

    @property
    def env_id(self) -> str:
        return f"safectrl/{self.name.title().replace('_', '')}-v0"


# ---------------------------------------------------------------------------------------------
# Strict loading


def _type_name(tp: Any) -> str:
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
    if origin is tuple:
        return "a list of numbers"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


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
            if not isinstance(raw, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in raw):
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
            raise TaskError(f"task file '{path}' does not exist; give a path to a .toml file or one of: {', '.join(builtin_names())}")
        return path
    path = tasks_dir() / f"{text}.toml"
    if not path.is_file():
        names = builtin_names()
        close = difflib.get_close_matches(text, names, n=3)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise TaskError(f"unknown task {text!r}.{hint} Valid tasks: {', '.join(names)}; or give a path to a .toml file.")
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
    dim: int = field(metadata=_rng(2, 3))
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
