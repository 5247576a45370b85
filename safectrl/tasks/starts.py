"""The start states (and targets) of evaluation episodes, drawn once per task.

A deterministic controller, or a learned policy evaluated deterministically, repeats itself from
a fixed start: twenty evaluation episodes from one start are one episode twenty times. So
evaluation episodes start from a set of states drawn from the region the task file declares
(``[evaluation]``, :class:`~safectrl.tasks.spec.Evaluation`), the same set for every method and
seed (common random numbers), and each episode is a sample.

The set is a function of the task and a named **stream** only: ``"eval"`` (the evaluation and
perturbed episodes, and the learned policy alone, all on the same starts) and ``"train"`` (the
training-phase episodes of the methods that do not learn, a set apart, so that they are not the
evaluation's episodes again). A longer set begins with the shorter one.

    >>> from safectrl import tasks
    >>> from safectrl.tasks.starts import episode_starts
    >>> starts = episode_starts(tasks.load("circumnavigation"), 3)
    >>> len(starts), sorted(starts[0])
    (3, ['start'])
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safectrl.errors import TaskError

STREAMS = {"eval": 0, "train": 1}
"""The named sets of a task: each its own random stream under the task's ``evaluation.seed``."""

MAX_TRIES = 10_000
"""Draws tried for one point before the region is declared too crowded (the task check refuses a
region that is under 1% clear, and one from which no start can be drawn)."""


def start_box(spec: Any) -> tuple[np.ndarray, np.ndarray]:
    """The box evaluation starts are drawn in: ``[evaluation] start_low/high``, else the start's
    noise box (``start.position +- start.noise``, clipped to the workspace)."""
    ev = spec.evaluation
    if ev.start_low:
        return np.array(ev.start_low, dtype=float), np.array(ev.start_high, dtype=float)
    p, n = np.array(spec.start.position, dtype=float), spec.start.noise
    lo, hi = np.array(spec.workspace.low), np.array(spec.workspace.high)
    return np.clip(p - n, lo, hi), np.clip(p + n, lo, hi)


def episode_starts(spec: Any, count: int, stream: str = "eval") -> list[dict[str, np.ndarray]]:
    """``count`` reset options (``{"start": ...}``, plus ``"target"`` where the task declares a
    target box) for a task (:class:`~safectrl.tasks.spec.TaskSpec`): each start at least
    ``evaluation.clearance`` outside every constraint (a moving one: the whole region it sweeps)
    and more than the target's radius plus a step away from its target; a drawn target as clear,
    and more than four target radii from the start (the rule of random targets). The same task,
    count and stream give the same states."""
    if stream not in STREAMS:
        raise ValueError(f"stream {stream!r}: expected one of {', '.join(map(repr, STREAMS))}")
    ev = spec.evaluation
    rng = np.random.default_rng([int(ev.seed), STREAMS[stream]])
    cs = spec.swept_constraint_set()  # clear of a moving constraint at every moment of its motion
    lo, hi = start_box(spec)
    target_box = ((np.array(ev.target_low, dtype=float), np.array(ev.target_high, dtype=float)) if ev.target_low
                  else None)
    fixed_target = np.array(spec.target.position, dtype=float)
    near = spec.target.radius + spec.dynamics.max_step
    out: list[dict[str, np.ndarray]] = []
    for _ in range(int(count)):
        target = fixed_target
        if target_box is not None:
            target = _draw(rng, *target_box, lambda t: float(cs.signed_distance(t)) >= ev.clearance,
                           spec, "evaluation.target_low")

        def far(s: np.ndarray, t: np.ndarray = target) -> bool:
            if spec.grasp is not None:  # the goal is the tissue first: the start only has to be safe
                return True
            return np.linalg.norm(s - t) > (4 * spec.target.radius if target_box is not None else near)

        start = _draw(rng, lo, hi, lambda s, f=far: float(cs.signed_distance(s)) >= ev.clearance and f(s),
                      spec, "evaluation.start_low")
        out.append({"start": start, "target": target} if target_box is not None else {"start": start})
    return out


def _draw(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, ok: Any, spec: Any, key: str) -> np.ndarray:
    """A point uniform in ``[lo, hi]`` (the point itself when the box is flat) that passes ``ok``."""
    for _ in range(MAX_TRIES):
        p = rng.uniform(lo, hi) if np.any(hi > lo) else lo.copy()
        if ok(p):
            return p
    raise TaskError(f"{spec.source}: key '{key}': no point of the box [{lo.tolist()}, {hi.tolist()}] in "
                    f"{MAX_TRIES} draws is clear of the constraints by evaluation.clearance = "
                    f"{spec.evaluation.clearance} (and away from the target); move the box or lower the clearance")


__all__ = ["MAX_TRIES", "STREAMS", "episode_starts", "start_box"]
