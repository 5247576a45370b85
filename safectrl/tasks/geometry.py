"""Analytic constraint geometry: signed distances, written once for numpy and CasADi.

Each shape's formula is written a single time against a tiny array namespace (:class:`_NumpyOps`
or :class:`_CasadiOps`), so the numpy function used by the environments and tests and the CasADi
function used by MPC and filters cannot drift apart. Distances are in task units; negative inside.

Numpy inputs may be batched: ``p`` of shape ``(..., dim)`` gives distances of shape ``(...)``.
CasADi inputs are column vectors ``(dim, 1)``.

A region that moves rigidly (it translates, it never turns or deforms: :mod:`~safectrl.tasks.motion`)
is evaluated *translated*: the distance of ``p`` to the region moved by ``offset`` is the distance
of ``p - offset`` to the region at rest, one subtraction in front of the same formula, numpy and
CasADi alike (the ``offset`` and ``offsets`` arguments below). :class:`SweptShape` is the region a
moving shape sweeps over the whole of its motion, for the checks that must hold at every moment.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from safectrl.errors import TaskError

# Norms are floored at sqrt(1e-30) = 1e-15: the value moves by at most that, and the gradient
# of a norm at zero (the box's outside part for a point inside it) is 0 instead of NaN.
_TINY = 1e-30


class _NumpyOps:
    @staticmethod
    def norm(x: Any) -> Any:
        return np.sqrt(np.maximum(np.sum(x * x, axis=-1), _TINY))

    @staticmethod
    def dot(x: Any, y: Any) -> Any:
        return np.sum(x * y, axis=-1)

    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    abs = staticmethod(np.abs)

    @staticmethod
    def max_component(x: Any) -> Any:
        return np.max(x, axis=-1)

    @staticmethod
    def expand(s: Any) -> Any:
        """Turn a per-point scalar into something that broadcasts against a point."""
        return np.asarray(s)[..., None]


class _PointOps(_NumpyOps):
    """One point (shape ``(dim,)``): the same formulas, with scalar reductions (much faster)."""

    @staticmethod
    def norm(x: Any) -> Any:
        return math.sqrt(max(x @ x, _TINY))

    @staticmethod
    def dot(x: Any, y: Any) -> Any:
        return float(x @ y)

    @staticmethod
    def max_component(x: Any) -> Any:
        return float(x.max())

    @staticmethod
    def maximum(x: Any, y: float) -> Any:
        return max(x, y) if isinstance(x, float) else np.maximum(x, y)

    @staticmethod
    def minimum(x: Any, y: float) -> Any:
        return min(x, y) if isinstance(x, float) else np.minimum(x, y)

    @staticmethod
    def expand(s: Any) -> Any:
        return s


class _CasadiOps:
    @staticmethod
    def norm(x: Any) -> Any:
        return ca.sqrt(ca.fmax(ca.sum1(x * x), _TINY))

    @staticmethod
    def dot(x: Any, y: Any) -> Any:
        return ca.sum1(x * y)

    maximum = staticmethod(ca.fmax)
    minimum = staticmethod(ca.fmin)
    abs = staticmethod(ca.fabs)

    @staticmethod
    def max_component(x: Any) -> Any:
        return ca.mmax(x)

    @staticmethod
    def expand(s: Any) -> Any:
        return s


def _ball(p: Any, center: Any, radius: float, ops: Any) -> Any:
    """Disk (2-D) or sphere (3-D)."""
    return ops.norm(p - center) - radius


def _box(p: Any, center: Any, half_extents: Any, ops: Any) -> Any:
    """Axis-aligned box: exact Euclidean signed distance (outside) and depth (inside)."""
    q = ops.abs(p - center) - half_extents
    outside = ops.norm(ops.maximum(q, 0.0))
    inside = ops.minimum(ops.max_component(q), 0.0)
    return outside + inside


def _capsule(p: Any, a: Any, b: Any, radius: float, inv_length2: float, ops: Any) -> Any:
    """Capsule around the segment a-b (a vessel); ``inv_length2`` is 1 / |b - a|^2."""
    ab = b - a
    t = ops.dot(p - a, ab) * inv_length2
    t = ops.minimum(ops.maximum(t, 0.0), 1.0)
    return ops.norm(p - (a + ops.expand(t) * ab)) - radius


@dataclass(frozen=True)
class Shape:
    """One constraint region. ``kind`` is ``"ball"``, ``"box"`` or ``"capsule"``."""

    kind: str
    name: str
    center: tuple[float, ...] = ()
    radius: float = 0.0
    half_extents: tuple[float, ...] = ()
    a: tuple[float, ...] = ()
    b: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        # numpy copies of the parameters, made once (the hot path must not rebuild them)
        arrays = {k: np.asarray(getattr(self, k), dtype=float) for k in ("center", "half_extents", "a", "b")}
        _check_shape(self, arrays)
        object.__setattr__(self, "_arrays", arrays)
        ab = arrays["b"] - arrays["a"]
        object.__setattr__(self, "_inv_length2", 1.0 / float(ab @ ab) if self.kind == "capsule" else 0.0)

    def _evaluate(self, p: Any, ops: Any) -> Any:
        if ops is _CasadiOps:
            c = {k: ca.DM(list(getattr(self, k))) for k in ("center", "half_extents", "a", "b")}
        else:
            c = self._arrays  # type: ignore[attr-defined]
        if self.kind == "ball":
            return _ball(p, c["center"], self.radius, ops)
        if self.kind == "box":
            return _box(p, c["center"], c["half_extents"], ops)
        if self.kind == "capsule":
            return _capsule(p, c["a"], c["b"], self.radius, self._inv_length2, ops)  # type: ignore[attr-defined]
        raise ValueError(f"unknown shape kind {self.kind!r}")  # prevented by the task loader

    @property
    def dim(self) -> int:
        return len(self._arrays["a" if self.kind == "capsule" else "center"])  # type: ignore[attr-defined]

    def signed_distance(self, p: np.ndarray, offset: Any = None) -> np.ndarray:
        """Signed distance of point(s) ``p`` (``(..., dim)``) to the region, translated by
        ``offset`` (``(dim,)``, or anything that broadcasts against ``p``) when one is given."""
        p = np.asarray(p, dtype=float)
        return self._evaluate(p if offset is None else p - offset, _NumpyOps)

    def point_distance(self, p: np.ndarray, offset: np.ndarray | None = None) -> float:
        """Signed distance of one point (shape ``(dim,)``) as a float: the hot path."""
        return float(self._evaluate(p if offset is None else p - offset, _PointOps))

    def casadi(self, p: Any, offset: Any = None) -> Any:
        """The same distance as a CasADi expression of a (dim, 1) symbol (and of a (dim, 1)
        ``offset``, a symbol or numbers, when the region is translated)."""
        if offset is not None and not isinstance(offset, (ca.SX, ca.MX, ca.DM)):
            offset = ca.DM(np.asarray(offset, dtype=float).reshape(-1).tolist())
        return self._evaluate(p if offset is None else p - offset, _CasadiOps)


def _check_shape(shape: Shape, arrays: dict[str, np.ndarray]) -> None:
    """A shape that can be evaluated: known kind, finite parameters of one dimension, positive
    sizes, a capsule of non-zero length (the task loader says the same per key, naming the file)."""
    need = {"ball": ("center",), "box": ("center", "half_extents"), "capsule": ("a", "b")}.get(shape.kind)
    if need is None:
        raise TaskError(f"constraint {shape.name!r}: unknown kind {shape.kind!r}; expected 'ball', 'box' or 'capsule'")
    sizes = {arrays[k].shape for k in need}
    if len(sizes) != 1 or next(iter(sizes)) not in ((2,), (3,)):
        raise TaskError(f"constraint {shape.name!r} ({shape.kind}): {', '.join(need)} must be vectors of 2 or 3 "
                        f"numbers each, got shapes {[arrays[k].shape for k in need]}")
    values = [arrays[k] for k in need] + ([np.asarray(float(shape.radius))] if shape.kind != "box" else [])
    if not all(np.isfinite(v).all() for v in values):
        raise TaskError(f"constraint {shape.name!r} ({shape.kind}): its parameters must be finite")
    if shape.kind == "box" and not (arrays["half_extents"] > 0).all():
        raise TaskError(f"constraint {shape.name!r} (box): every half-extent must be > 0, got {shape.half_extents}")
    if shape.kind != "box" and not shape.radius > 0:
        raise TaskError(f"constraint {shape.name!r} ({shape.kind}): the radius must be > 0, got {shape.radius}")
    if shape.kind == "capsule" and float(np.max(np.abs(arrays["b"] - arrays["a"]))) == 0.0:
        raise TaskError(f"constraint {shape.name!r} (capsule): 'a' and 'b' must differ")


class SweptShape:
    """The region a shape sweeps as it is translated through each of ``offsets`` (``(k, dim)``),
    grown by ``slack``: signed distance ``min_k d(p - o_k) - slack``.

    With ``slack`` at least the largest distance from a point of the motion's path to the nearest
    of the ``offsets``, the region holds every pose of the shape along that path (a signed
    distance moves by at most the translation), so a point outside it is outside the shape at
    every moment. :mod:`~safectrl.tasks.motion` gives the offsets and the slack of each motion."""

    def __init__(self, shape: Shape, offsets: np.ndarray, slack: float) -> None:
        self.shape = shape
        self.kind, self.name = shape.kind, shape.name
        self.offsets = np.atleast_2d(np.asarray(offsets, dtype=float))
        self.slack = float(slack)
        if self.offsets.shape[1:] != (shape.dim,) or not np.isfinite(self.offsets).all():
            raise TaskError(f"constraint {shape.name!r}: the swept offsets must be finite {shape.dim}-vectors, "
                            f"got shape {self.offsets.shape}")
        if not (math.isfinite(self.slack) and self.slack >= 0.0):
            raise TaskError(f"constraint {shape.name!r}: the swept slack must be finite and >= 0, got {slack}")

    @property
    def dim(self) -> int:
        return self.shape.dim

    @property
    def extent(self) -> float:
        """How far the swept region reaches beyond the shape at rest, at most: the largest offset
        plus the slack (a point that much outside the shape at rest is outside the region)."""
        return float(np.max(np.linalg.norm(self.offsets, axis=1))) + self.slack

    def signed_distance(self, p: np.ndarray, offset: Any = None) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        p = p if offset is None else p - offset
        out = self.shape.signed_distance(p, self.offsets[0])
        for o in self.offsets[1:]:  # one pose at a time: memory of one batch, not k of them
            out = np.minimum(out, self.shape.signed_distance(p, o))
        return out - self.slack

    def point_distance(self, p: np.ndarray, offset: np.ndarray | None = None) -> float:
        p = np.asarray(p, dtype=float) if offset is None else np.asarray(p, dtype=float) - offset
        return float(np.min(self.shape.signed_distance(p - self.offsets))) - self.slack  # the k poses as one batch

    def casadi(self, p: Any, offset: Any = None) -> Any:
        p = p if offset is None else p - offset
        out = None
        for o in self.offsets:
            v = self.shape.casadi(p - ca.DM(o.tolist()))
            out = v if out is None else ca.fmin(out, v)
        return out - self.slack


class ConstraintSet:
    """The union of a task's constraint regions: the signed distance is the minimum over shapes.

    Every method takes ``offsets``, one translation per shape (numpy: ``(n_shapes, dim)``;
    CasADi: a ``(dim, n_shapes)`` matrix, column ``i`` for shape ``i``), for regions that move;
    ``None`` is every region at rest."""

    def __init__(self, shapes: Sequence[Shape | SweptShape], dim: int) -> None:
        if not shapes:
            raise TaskError("a constraint set needs at least one shape")
        if any(s.dim != dim for s in shapes):
            raise TaskError(f"every shape of a {dim}-D constraint set must be {dim}-D")
        self.shapes = tuple(shapes)
        self.dim = dim
        self._casadi_fn: ca.Function | None = None
        self._casadi_translated_fn: ca.Function | None = None

    def signed_distance(self, p: np.ndarray, offsets: Any = None) -> np.ndarray:
        """Signed distance of point(s) ``p`` (shape ``(..., dim)``) to the union; < 0 is a violation."""
        p = np.asarray(p, dtype=float)
        if offsets is None:
            values = [s.signed_distance(p) for s in self.shapes]
        else:
            values = [s.signed_distance(p, o) for s, o in zip(self.shapes, offsets, strict=True)]
        return values[0] if len(values) == 1 else np.minimum.reduce(values)

    def point_distance(self, p: np.ndarray, offsets: np.ndarray | None = None) -> float:
        """Signed distance of one point ``p`` (shape ``(dim,)``, float64) as a float."""
        if offsets is not None:
            return min(s.point_distance(p, o) for s, o in zip(self.shapes, offsets, strict=True))
        if len(self.shapes) == 1:
            return self.shapes[0].point_distance(p)
        return min(s.point_distance(p) for s in self.shapes)

    def casadi_expression(self, p: Any, offsets: Any = None) -> Any:
        values = [s.casadi(p, None if offsets is None else offsets[:, i]) for i, s in enumerate(self.shapes)]
        out = values[0]
        for v in values[1:]:
            out = ca.fmin(out, v)
        return out

    def casadi_function(self, translated: bool = False) -> ca.Function:
        """``h(p) -> signed distance`` as a ``casadi.Function`` (built once, then cached); with
        ``translated``, ``h(p, offsets)``, ``offsets`` the ``(dim, n_shapes)`` translations."""
        if not translated:
            if self._casadi_fn is None:
                p = ca.SX.sym("p", self.dim)
                self._casadi_fn = ca.Function("signed_distance", [p], [self.casadi_expression(p)], ["p"], ["h"])
            return self._casadi_fn
        if self._casadi_translated_fn is None:
            p, c = ca.SX.sym("p", self.dim), ca.SX.sym("offsets", self.dim, len(self.shapes))
            self._casadi_translated_fn = ca.Function("signed_distance_translated", [p, c],
                                                     [self.casadi_expression(p, c)], ["p", "offsets"], ["h"])
        return self._casadi_translated_fn

    def violated(self, p: np.ndarray) -> np.ndarray:
        return self.signed_distance(p) < 0.0
