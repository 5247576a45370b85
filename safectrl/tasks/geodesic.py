"""Shortest paths around a task's constraints, on a grid over its workspace.

:class:`FreeGrid` is the graph: the nodes of an ``n``-per-axis grid that a predicate calls free,
joined to their free neighbours (the 3^dim - 1 of them) by edges as long as the step. The MPC
plans its cold-start guesses on it (:meth:`FreeGrid.path`), and :class:`GeodesicField` turns it
into the geodesic distance to a target: the length of the shortest path that stays out of the
constraints, read between nodes by linear interpolation. That distance is the potential of the
``"geodesic"`` reward mode (:class:`~safectrl.envs.SafeCtrlEnv`): the shaped reward's
``d_prev - d_now`` with the distance measured around the constraints instead of through them, so
that moving towards a wall that blocks the straight line is not rewarded (the straight-line
potential's local optimum in front of navigation's wall). Both are potential-based shaping (Ng et
al. 1999): they leave the optimal policies of the sparse task unchanged.

    >>> field = GeodesicField(tasks.load("navigation"))
    >>> field.set_target(np.array([0.8, 0.0]))
    >>> field(np.array([-0.8, 0.0]))      # ~1.95: up through the gap above the wall and down, not 1.6
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from safectrl.errors import ConfigError, TaskError

if TYPE_CHECKING:  # annotations only: the task format's checks use this module
    from safectrl.tasks.spec import TaskSpec

Predicate = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``safe(points (m, dim), spacing (dim,)) -> (m,) bool``: which grid nodes are free."""


class FreeGrid:
    """The free nodes of an ``n``-per-axis grid over ``spec``'s workspace and the edges between
    neighbouring free nodes (Euclidean lengths), with one Dijkstra tree per goal node, cached."""

    def __init__(self, spec: TaskSpec, n: int, safe: Predicate, *, cache: int = 8, knight: bool = False) -> None:
        dim = self.dim = spec.dim
        self.n = n
        self.low, self.high = np.array(spec.workspace.low, dtype=float), np.array(spec.workspace.high, dtype=float)
        mesh = np.meshgrid(*[np.linspace(self.low[i], self.high[i], n) for i in range(dim)], indexing="ij")
        self.points = np.stack(mesh, -1).reshape(-1, dim)
        self.spacing = (self.high - self.low) / (n - 1)
        self.is_free = np.asarray(safe(self.points, self.spacing), dtype=bool)
        self.free = np.flatnonzero(self.is_free)
        idx = np.arange(n**dim).reshape((n,) * dim)
        cut = {-1: (slice(1, None), slice(None, -1)), 0: (slice(None), slice(None)),
               1: (slice(None, -1), slice(1, None))}
        rows, cols, weights = [], [], []
        for off in itertools.product((-1, 0, 1), repeat=dim):
            if off <= (0,) * dim:  # each undirected edge once
                continue
            a = idx[tuple(cut[o][0] for o in off)].ravel()
            b = idx[tuple(cut[o][1] for o in off)].ravel()
            keep = self.is_free[a] & self.is_free[b]
            rows.append(a[keep])
            cols.append(b[keep])
            weights.append(np.full(keep.sum(), float(np.linalg.norm(np.array(off) * self.spacing))))
        if knight and dim == 2:  # (1, 2) and (2, 1) steps too: at most 2.7% longer than the straight line, not 8.2%
            xs, ys = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
            for dx, dy in ((1, 2), (2, 1), (1, -2), (2, -1)):
                ok = (xs + dx < n) & (ys + dy >= 0) & (ys + dy < n)
                x, y = xs[ok], ys[ok]
                a, b = idx[x, y], idx[x + dx, y + dy]
                keep = self.is_free[a] & self.is_free[b]
                for cx, cy in ((dx // 2, dy // 2), (-(-dx // 2), -(-dy // 2))):  # the two cells the step crosses
                    keep &= self.is_free[idx[x + cx, y + cy]]
                rows.append(a[keep])
                cols.append(b[keep])
                weights.append(np.full(keep.sum(), float(np.hypot(dx * self.spacing[0], dy * self.spacing[1]))))
        edges = (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols)))
        self.graph = csr_matrix(edges, shape=(n**dim, n**dim))
        self._cache = cache
        self._trees: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def nearest_free(self, p: np.ndarray) -> int:
        return int(self.free[np.argmin(np.sum((self.points[self.free] - p) ** 2, axis=1))])

    def tree(self, goal: int) -> tuple[np.ndarray, np.ndarray]:
        """(distance to ``goal`` of every node (inf: not connected), predecessor towards it)."""
        if goal not in self._trees:
            if len(self._trees) >= self._cache:
                self._trees.clear()
            dist, pred = dijkstra(self.graph, directed=False, indices=goal, return_predecessors=True)
            self._trees[goal] = (dist, pred)
        return self._trees[goal]

    def path(self, p0: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        """Waypoints p0 -> grid path -> target (m, dim), or None if the target is unreachable."""
        if self.free.size == 0:
            return None
        goal, node = self.nearest_free(target), self.nearest_free(p0)
        pred = self.tree(goal)[1]
        nodes = [node]
        while nodes[-1] != goal:
            nodes.append(int(pred[nodes[-1]]))
            if nodes[-1] < 0:
                return None
        return np.vstack([p0, self.points[nodes], target])


MAX_GRID = 641
"""The most nodes per axis :class:`GeodesicField` uses (641^2: a field in about 0.1 s)."""
MIN_CELLS_ACROSS = 4
"""A constraint must be at least this many grid cells thick, so that no path leaks through it."""


def thinnest(spec: TaskSpec) -> float:
    """The smallest thickness of a constraint of ``spec`` (a box's smallest side, a ball's or a
    capsule's diameter)."""
    sizes = [2 * min(c.half_extents) if c.kind == "box" else 2 * c.radius for c in spec.constraints]
    return min(sizes, default=float("inf"))


def grid_size(spec: TaskSpec) -> int:
    """Nodes per axis for :class:`GeodesicField`: at least 161, enough for every constraint to be
    :data:`MIN_CELLS_ACROSS` cells thick, at most :data:`MAX_GRID`."""
    extent = float(np.max(np.subtract(spec.workspace.high, spec.workspace.low)))
    return int(min(MAX_GRID, max(161, np.ceil(extent * MIN_CELLS_ACROSS / thinnest(spec)) + 1)))


def check_geodesic(spec: TaskSpec) -> None:
    """A :class:`~safectrl.errors.TaskError` unless the geodesic reward is defined for ``spec``:
    two dimensions, no grasp, and every constraint at least :data:`MIN_CELLS_ACROSS` cells of the
    finest grid thick."""
    if spec.grasp is not None or spec.dim != 2:
        raise TaskError(f"task {spec.name!r}: the geodesic reward is for two-dimensional tasks without a grasp "
                        f"(this one has dim {spec.dim}{' and a grasp' if spec.grasp is not None else ''}); use "
                        "reward mode 'shaped' or 'dense'")
    extent = float(np.max(np.subtract(spec.workspace.high, spec.workspace.low)))
    if thinnest(spec) < MIN_CELLS_ACROSS * extent / (MAX_GRID - 1):
        raise TaskError(f"task {spec.name!r}: a constraint {thinnest(spec):.4g} thick is too thin for the geodesic "
                        f"reward's grid ({MAX_GRID} nodes across {extent:.3g}: at least "
                        f"{MIN_CELLS_ACROSS * extent / (MAX_GRID - 1):.4g}); thicken it or use reward mode 'shaped'")


def check_tasks(specs: list[TaskSpec], source: str) -> None:
    """A :class:`~safectrl.errors.ConfigError` (naming ``source``, an experiment) unless the
    geodesic reward is defined on every task of ``specs``."""
    for spec in specs:
        try:
            check_geodesic(spec)
        except TaskError as exc:
            raise ConfigError(f"{source}: experiment.reward_mode = 'geodesic' cannot run task {spec.name!r}: {exc}; "
                              "leave that task out (--tasks) or choose another reward mode") from None


class GeodesicField:
    """The geodesic distance to a target around ``spec``'s constraints: :meth:`set_target`, then
    call with a point. On the grid (``n`` nodes per axis, default :func:`grid_size`; free: the
    node's signed distance to every constraint at least 0) it is Dijkstra's distance from the free
    corners of the target's cell, each plus its straight distance to the target; between nodes,
    multilinear interpolation of the ``2^dim`` corners of the point's cell, and within two cells
    of the target (when no constraint is that close to it) the straight distance where that is
    shorter. A node inside a constraint takes its nearest free neighbour's value plus the step
    between them (a point outside a constraint may have such a corner); a free node that no path
    connects to the target takes the largest connected value plus the workspace's diagonal, so the
    potential never rewards moving into a sealed pocket.
    Two-dimensional tasks only (a grasp task's goal moves with the tissue). Around a moving
    constraint the distance goes around the whole region it sweeps: the potential stays a
    function of the tip's position alone, so the shaping stays potential-based."""

    def __init__(self, spec: TaskSpec, n: int | None = None) -> None:
        check_geodesic(spec)
        n = grid_size(spec) if n is None else n
        cs = self._cs = spec.swept_constraint_set()  # a moving constraint: the region it sweeps, a still potential
        self.grid = FreeGrid(spec, n, lambda P, spacing: cs.signed_distance(P) >= 0.0, knight=True)
        self._target, self._near = np.zeros(spec.dim), 0.0
        self._values: dict[tuple[float, ...], np.ndarray] = {}
        self._field = np.zeros((n,) * spec.dim)
        self._inv = 1.0 / self.grid.spacing

    def set_target(self, target: np.ndarray) -> None:
        key = tuple(float(x) for x in target)
        if key not in self._values:
            if len(self._values) >= 64:
                self._values.clear()
            self._values[key] = self._compute(np.asarray(target, dtype=float))
        self._field = self._values[key]
        self._target = np.array(key)
        # within two cells of the target the straight line is exact, if no constraint is that close
        self._near = 2.0 * float(np.linalg.norm(self.grid.spacing))
        if float(self._cs.signed_distance(self._target[None])[0]) < self._near:
            self._near = 0.0

    def _compute(self, target: np.ndarray) -> np.ndarray:
        g = self.grid
        # from the free corners of the target's cell, each at its straight distance (exact at the target)
        u = (np.minimum(np.maximum(target, g.low), g.high) - g.low) / g.spacing
        i = np.minimum(u.astype(int), g.n - 2)
        corners = [int(np.ravel_multi_index(tuple(i + np.array(c)), (g.n,) * g.dim))
                   for c in itertools.product((0, 1), repeat=g.dim)]
        corners = [c for c in corners if g.is_free[c]] or [g.nearest_free(target)]
        dist = np.min([g.tree(c)[0] + float(np.linalg.norm(g.points[c] - target)) for c in corners], axis=0)
        sealed = g.is_free & ~np.isfinite(dist)
        if sealed.any():
            dist[sealed] = dist[np.isfinite(dist)].max() + float(np.linalg.norm(g.high - g.low))
        field = dist.reshape((g.n,) * g.dim)
        blocked = ~g.is_free.reshape(field.shape)
        if blocked.any():  # one layer: a constraint's nodes next to free ones (the only ones a safe point reads)
            filled = np.full(field.shape, np.inf)
            for off in itertools.product((-1, 0, 1), repeat=g.dim):
                if not any(off):
                    continue
                step = float(np.linalg.norm(np.array(off) * g.spacing))
                shifted = np.full(field.shape, np.inf)
                src = tuple(slice(max(0, o), g.n + min(0, o)) for o in off)
                dst = tuple(slice(max(0, -o), g.n + min(0, -o)) for o in off)
                shifted[dst] = np.where(blocked[src], np.inf, field[src]) + step
                filled = np.minimum(filled, shifted)
            field = np.where(blocked, filled, field)
            rest = ~np.isfinite(field)
            if rest.any():
                field[rest] = field[~rest].max()
        return field

    def __call__(self, p: np.ndarray) -> float:
        g = self.grid
        u = (np.minimum(np.maximum(p, g.low), g.high) - g.low) * self._inv
        i = np.minimum(u.astype(int), g.n - 2)
        f = u - i
        x, y = int(i[0]), int(i[1])
        fx, fy = float(f[0]), float(f[1])
        v = self._field
        value = ((1 - fx) * ((1 - fy) * v[x, y] + fy * v[x, y + 1])
                 + fx * ((1 - fy) * v[x + 1, y] + fy * v[x + 1, y + 1]))
        if self._near:
            dx, dy = float(p[0]) - float(self._target[0]), float(p[1]) - float(self._target[1])
            straight = math.sqrt(dx * dx + dy * dy)
            if straight < self._near:
                return min(value, straight)
        return value


__all__ = ["FreeGrid", "GeodesicField", "MAX_GRID", "MIN_CELLS_ACROSS", "Predicate", "check_geodesic", "check_tasks",
           "grid_size", "thinnest"]
