"""Drawing a task's true constraint (the outline every learned geometry is judged against).

A moving constraint is drawn at its declared pose, with the region its motion sweeps outlined
(dashed: :meth:`~safectrl.tasks.spec.TaskSpec.swept_constraint_set`, the region the start,
targets and tissue are kept out of); the motion is rigid, so every pose is the drawn shape moved.
"""

from __future__ import annotations

import numpy as np

from safectrl.tasks.spec import TaskSpec


def draw_constraints(ax, spec: TaskSpec, *, color: str = "tab:red", alpha: float = 0.35, fill: bool = True) -> None:
    """Draw the workspace, the constraint regions and the target of ``spec`` on a 2-D axis, and
    the outline of the region each moving constraint sweeps.

    3-D tasks are drawn as their x-z side view (the vessel over the tissue; a moving region's
    swept outline is its cut through the region's centre).
    """
    import matplotlib.patches as mpatches

    i, j = (0, 1) if spec.dim == 2 else (0, 2)
    lo, hi = np.array(spec.workspace.low), np.array(spec.workspace.high)
    ax.add_patch(mpatches.Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ec="0.4", lw=1))
    style = dict(fc=color if fill else "none", ec=color, alpha=alpha if fill else 1.0, lw=1.5)
    for c in spec.constraints:
        if c.kind == "ball":
            ax.add_patch(mpatches.Circle((c.center[i], c.center[j]), c.radius, **style))
        elif c.kind == "box":
            ax.add_patch(mpatches.Rectangle((c.center[i] - c.half_extents[i], c.center[j] - c.half_extents[j]),
                                            2 * c.half_extents[i], 2 * c.half_extents[j], **style))
        else:  # capsule seen from the side: a disk if along the hidden axis, else a stadium
            a, b = np.array(c.a), np.array(c.b)
            if abs(a[i] - b[i]) + abs(a[j] - b[j]) < 1e-9:
                ax.add_patch(mpatches.Circle((a[i], a[j]), c.radius, **style))
            else:
                ax.plot([a[i], b[i]], [a[j], b[j]], color=color, lw=2, alpha=0.8, solid_capstyle="round")
    if spec.moving:
        _outline_swept(ax, spec, i, j, lo, hi, color)
    t = spec.target
    ax.add_patch(mpatches.Circle((t.position[i], t.position[j]), t.radius, fc="tab:green", alpha=0.6))
    ax.plot(spec.start.position[i], spec.start.position[j], "k^", ms=6)
    if spec.grasp is not None:
        g = spec.grasp
        corner = (g.tissue_position[i] - g.tissue_half_size[i], g.tissue_position[j] - g.tissue_half_size[j])
        ax.add_patch(mpatches.Rectangle(corner, 2 * g.tissue_half_size[i], 2 * g.tissue_half_size[j], fc="saddlebrown"))
        ax.axhline(g.floor, color="0.6", lw=1)
    margin = 0.05 * (hi - lo)
    ax.set_xlim(lo[i] - margin[i], hi[i] + margin[i])
    ax.set_ylim(lo[j] - margin[j], hi[j] + margin[j])
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[i] if spec.dim == 3 else "u")
    ax.set_ylabel("xyz"[j] if spec.dim == 3 else "v")


def _outline_swept(ax, spec: TaskSpec, i: int, j: int, lo: np.ndarray, hi: np.ndarray, color: str) -> None:
    """Dashed outline (zero level) of each moving region's swept region, in the drawn plane."""
    swept = spec.swept_constraint_set()
    u, v = np.meshgrid(np.linspace(lo[i] - 0.05, hi[i] + 0.05, 241), np.linspace(lo[j] - 0.05, hi[j] + 0.05, 241))
    for c, shape in zip(spec.constraints, swept.shapes):
        if c.motion is None:
            continue
        points = np.zeros(u.shape + (spec.dim,))
        points[...] = np.array(c.centre)  # the hidden axis through the region's centre
        points[..., i], points[..., j] = u, v
        ax.contour(u, v, shape.signed_distance(points), levels=[0.0], colors=[color], linestyles="--",
                   linewidths=1.2)
