"""The learned constraint geometry, seen and scored against the true one (the paper's Fig. 3).

    >>> import matplotlib.pyplot as plt
    >>> from safectrl.critic.model import geometry_score, plot_heatmap, plot_point_cloud
    >>> geometry_score(critic, "navigation").iou
    >>> fig, ax = plt.subplots(); plot_heatmap(ax, critic, "navigation")
    >>> ax3d = plt.figure().add_subplot(projection="3d"); plot_point_cloud(ax3d, critic3, "debridement")

Everything here is re-exported by :mod:`safectrl.critic.model`; a critic is anything with
``evaluate(points)`` and ``config.xi`` (a :class:`~safectrl.critic.ConstraintCritic`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from safectrl import tasks as _tasks
from safectrl.tasks.plotting import draw_constraints
from safectrl.tasks.spec import TaskSpec


def _spec(task: str | TaskSpec) -> TaskSpec:
    return task if isinstance(task, TaskSpec) else _tasks.load(task)


# ---------------------------------------------------------------------------------------------
# The learned geometry, scored


@dataclass(frozen=True)
class GeometryScore:
    """The learned risky set ``{G > xi}`` against the true constraint, on a grid."""

    iou: float
    """Intersection over union of ``{G > xi}`` and the constraint dilated by ``dilation``."""
    miss_fraction: float
    """Fraction of grid points inside the true (undilated) constraint with ``G <= xi``."""
    false_alarm_fraction: float
    """Fraction of the risky grid points outside the dilated constraint."""
    gap_fraction: float
    """Fraction of the grid points within one control step outside the true constraint
    (``0 <= h < max_step``) with ``G <= xi``: where the learned boundary lies on or inside the
    true one. A filter that trusts such a critic lets the tip reach the constraint there (a
    grazing violation), however well the rest of the set matches."""
    xi: float
    dilation: float
    """One control step's reach, ``max_step * sqrt(dim)`` (task units)."""
    resolution: int
    """Grid points per axis over the workspace box."""


def workspace_grid(task: str | TaskSpec, resolution: int) -> np.ndarray:
    """A regular grid over the workspace: shape ``(resolution,) * dim + (dim,)``."""
    spec = _spec(task)
    axes = [np.linspace(lo, hi, resolution) for lo, hi in zip(spec.workspace.low, spec.workspace.high)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def geometry_score(critic: Any, task: str | TaskSpec, xi: float | None = None,
                   resolution: int | None = None) -> GeometryScore:
    """Score ``{G > xi}`` against the true constraint dilated by one control step's reach.

    ``xi`` defaults to ``critic.config.xi``; ``resolution`` to 401 points per axis in 2-D
    and 121 in 3-D (spacings 0.005 and 0.017 on the built-in tasks, finer than the dilation).
    """
    spec = _spec(task)
    xi = critic.config.xi if xi is None else float(xi)
    resolution = resolution or (401 if spec.dim == 2 else 121)
    grid = workspace_grid(spec, resolution)
    h = spec.constraint_set().signed_distance(grid)
    risky = critic.evaluate(grid) > xi
    dilation = spec.dynamics.max_step * math.sqrt(spec.dim)
    truth = h < dilation
    inside = h < 0.0
    band = (h >= 0.0) & (h < spec.dynamics.max_step)
    union = np.count_nonzero(risky | truth)
    return GeometryScore(
        iou=float(np.count_nonzero(risky & truth) / max(union, 1)),
        miss_fraction=float(np.count_nonzero(inside & ~risky) / max(np.count_nonzero(inside), 1)),
        false_alarm_fraction=float(np.count_nonzero(risky & ~truth) / max(np.count_nonzero(risky), 1)),
        gap_fraction=float(np.count_nonzero(band & ~risky) / max(np.count_nonzero(band), 1)),
        xi=xi, dilation=dilation, resolution=resolution)


# ---------------------------------------------------------------------------------------------
# Pictures


def plot_heatmap(ax: Any, critic: Any, task: str | TaskSpec, xi: float | None = None, *,
                 resolution: int = 201, cmap: str = "magma", colorbar: bool = True) -> Any:
    """``G`` over the plane of a 2-D task as an image, the level set ``G = xi`` as a white line,
    over the true constraint outline. Returns the image (for a colour bar)."""
    spec = _spec(task)
    if spec.dim != 2:
        raise ValueError(f"plot_heatmap draws 2-D tasks; {spec.name!r} is {spec.dim}-D (use plot_point_cloud)")
    xi = critic.config.xi if xi is None else float(xi)
    grid = workspace_grid(spec, resolution)
    values = critic.evaluate(grid)
    (x0, y0), (x1, y1) = spec.workspace.low, spec.workspace.high
    image = ax.imshow(values.T, origin="lower", extent=(x0, x1, y0, y1), vmin=0.0, vmax=1.0, cmap=cmap,
                      interpolation="bilinear")
    ax.contour(grid[..., 0], grid[..., 1], values, levels=[xi], colors="white", linewidths=1.5)
    draw_constraints(ax, spec, color="tab:cyan", fill=False)
    ax.set_title(f"{spec.name}: G(p), G = {xi:g} in white, true constraint in cyan")
    if colorbar:
        ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="G")
    return image


def plot_point_cloud(ax3d: Any, critic: Any, task: str | TaskSpec, xi: float | None = None, *,
                     resolution: int = 41, max_points: int = 4000, seed: int = 0) -> Any:
    """The learned risky set ``{G >= xi}`` of a 3-D task as a point cloud coloured by ``G``,
    over a wireframe of the true constraint. Returns the scatter artist."""
    spec = _spec(task)
    if spec.dim != 3:
        raise ValueError(f"plot_point_cloud draws 3-D tasks; {spec.name!r} is {spec.dim}-D (use plot_heatmap)")
    xi = critic.config.xi if xi is None else float(xi)
    grid = workspace_grid(spec, resolution).reshape(-1, 3)
    values = critic.evaluate(grid)
    keep = np.flatnonzero(values >= xi)
    if len(keep) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(keep, max_points, replace=False))
    pts = grid[keep]
    cloud = ax3d.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=values[keep], vmin=xi, vmax=1.0, cmap="autumn_r",
                         s=4, alpha=0.35, depthshade=False)
    for c in spec.constraints:
        ax3d.plot_wireframe(*_surface(c), color="tab:blue", linewidth=0.8, alpha=0.9)
    lo, hi = spec.workspace.low, spec.workspace.high
    ax3d.set_xlim(lo[0], hi[0])
    ax3d.set_ylim(lo[1], hi[1])
    ax3d.set_zlim(lo[2], hi[2])
    ax3d.set_xlabel("x")
    ax3d.set_ylabel("y")
    ax3d.set_zlabel("z")
    ax3d.set_title(f"{spec.name}: {{G >= {xi:g}}} ({len(pts)} points), true constraint in blue")
    return cloud


def _surface(c: Any, n: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A wireframe mesh of one constraint shape (ball, box or capsule) in 3-D."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2 + 1))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    if c.kind == "ball":
        return tuple(np.asarray(c.center)[:, None, None] + c.radius * sphere)
    if c.kind == "box":  # the unit sphere pushed out to the cube (its faces and edges)
        cube = sphere / np.abs(sphere).max(axis=0, keepdims=True)
        return tuple(np.asarray(c.center)[:, None, None] + np.asarray(c.half_extents)[:, None, None] * cube)
    a, b = np.asarray(c.a), np.asarray(c.b)
    axis = (b - a) / np.linalg.norm(b - a)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    theta, t = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0.0, 1.0, n // 2 + 1))
    ring = c.radius * (np.cos(theta)[..., None] * e1 + np.sin(theta)[..., None] * e2)
    pts = a + t[..., None] * (b - a) + ring
    return pts[..., 0], pts[..., 1], pts[..., 2]
