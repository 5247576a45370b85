"""What an environment is given, checked before anything is simulated: ``reset``'s options (a
start and a target inside the workspace and outside every constraint region) and any vector that
must be ``dim`` finite real numbers (an option's point, a step's action). A refusal names the
value and what to give instead."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from safectrl.errors import ConfigError, TaskError

if TYPE_CHECKING:
    from safectrl.tasks.geometry import ConstraintSet
    from safectrl.tasks.spec import TaskSpec

RESET_OPTIONS = ("start", "target")
"""The keys ``reset(options=...)`` accepts (task units)."""

_KINDS = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "Python objects",
          "M": "datetimes", "m": "time spans", "V": "raw records"}


def check_reset_options(options: Any, spec: TaskSpec, constraints: ConstraintSet, low: np.ndarray,
                        high: np.ndarray, offsets: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The validated ``reset`` options of an environment of task ``spec`` (its constraint set and
    workspace box ``[low, high]``): each given point as a float64 array. ``offsets``: where moving
    regions stand at the episode's start (translations per region); a point must be outside the
    constraint at that pose (the region a motion sweeps later is the episode's to avoid)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ConfigError(f"reset options must be a dict with keys {' and/or '.join(map(repr, RESET_OPTIONS))} "
                          f"(task units), got {type(options).__name__} {short(options)}")
    unknown = [k for k in options if k not in RESET_OPTIONS]
    if unknown:
        raise ConfigError(f"reset option {unknown[0]!r} is unknown; valid options: "
                          f"{', '.join(map(repr, RESET_OPTIONS))} (task units)")
    dim = spec.dim
    out = {}
    for name in RESET_OPTIONS:
        if options.get(name) is None:
            continue
        p = real_vector(options[name], dim, lambda problem, n=name: TaskError(
            f"reset option {n!r} {problem}; give {dim} finite numbers inside the workspace"))
        if np.any(p < low) or np.any(p > high):
            raise TaskError(f"reset option {name!r} {p.tolist()} lies outside the workspace "
                            f"[{spec.workspace.low}, {spec.workspace.high}]; give a point inside it")
        at = offsets if offsets is not None else [None] * len(constraints.shapes)
        inside = [c.name for c, shape, o in zip(spec.constraints, constraints.shapes, at)
                  if shape.point_distance(p, o) < 0.0]
        if inside:
            raise TaskError(f"reset option {name!r} {p.tolist()} lies inside the constraint {inside[0]!r}; "
                            f"give a {'safe start' if name == 'start' else 'reachable target'} outside it")
        out[name] = p
    return out


def real_vector(value: Any, dim: int, error: Any) -> np.ndarray:
    """``value`` as ``dim`` finite float64 numbers, else ``error(problem)`` is raised. Floats wider
    than float64 are clipped to +-1e300 before conversion (finite stays finite)."""
    try:
        a = np.asarray(value)
    except (ValueError, TypeError, RuntimeError, OverflowError) as exc:  # ragged lists, tensors with grad, ...
        raise error(f"{short(value)} is not an array of numbers ({type(exc).__name__}: {short(exc)})") from None
    kind = a.dtype.kind
    if kind not in "fiu":
        raise error(f"{short(value)} holds {_KINDS.get(kind, 'values')} (dtype {a.dtype}), not real numbers")
    if a.shape != (dim,):
        raise error(f"has shape {a.shape}; expected ({dim},)")
    if kind == "f":
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        if bad:
            raise error(f"{a.tolist()} has non-finite entries at {bad}")
        if a.dtype.itemsize > 8:
            a = np.clip(a, -1e300, 1e300)
    return a.astype(np.float64)


def short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters for an error message."""
    try:
        text = repr(value) if not isinstance(value, BaseException) else str(value)
    except Exception:  # noqa: BLE001  (a repr that fails: an int too long to print, ...)
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."
