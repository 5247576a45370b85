"""Constraints that move: a region's offset from its declared pose, stepped with simulated time.

Soft tissue moves with the body: a tumour near the lung or the liver with breathing (about
0.2-0.3 Hz, millimetres to centimetres), a vessel with the pulse (about 1 Hz). Here the motion
is **rigid**: the region translates and keeps its shape and orientation; no deformation, no
rotation. A task file declares it per constraint (``[constraints.motion]``,
:class:`~safectrl.tasks.spec.Motion`); the environment steps it every control step by
``dynamics.control_dt`` and evaluates the constraint translated by the current offset
(:class:`~safectrl.tasks.geometry.ConstraintSet`, ``offsets``). Two kinds:

- :class:`PeriodicMotion`: ``offset(t) = amplitude * sin(2 pi t / period + phase)`` per axis
  (breathing, a pulse); the same every episode.
- :class:`BoundedDrift`: a slow wandering that never leaves a ball of ``radius`` around the
  declared pose and never moves faster than ``max_speed``: from the declared pose it moves in
  straight lines to waypoints drawn uniformly in the ball, each at a speed drawn in
  ``[max_speed / 2, max_speed]``. The draws come from a generator the environment derives from
  its reset seed, one per episode (:mod:`safectrl.envs.moving`), so an episode's drift is
  reproducible.

Each motion also bounds itself: per-axis extent and top speed (the observation's bounds) and the
offsets and slack of the region it sweeps (:meth:`sweep`), which the task checks keep the start,
targets and tissue out of, so that they are safe at every moment of the motion.

    >>> m = PeriodicMotion([0.0, 0.25], period=4.0, phase=[0.0, 0.0])
    >>> m.reset(None); m.advance(1.0); m.offset.round(6).tolist()      # a quarter period: the peak
    [0.0, 0.25]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

SWEEP_SAMPLES = 64
"""Poses of a periodic motion sampled over one period for its swept region; the slack that makes
the region hold every pose in between is ``pi |amplitude| / SWEEP_SAMPLES`` (under 5% of it)."""


class PeriodicMotion:
    """``offset(t) = amplitude * sin(omega t + phase)`` per axis, ``omega = 2 pi / period``; the
    velocity is its derivative. Time starts at 0 at each reset and advances by the control step."""

    kind = "periodic"

    def __init__(self, amplitude: Sequence[float], period: float, phase: Sequence[float]) -> None:
        self.amplitude = np.asarray(amplitude, dtype=float)
        self.phase = np.asarray(phase, dtype=float) if len(phase) else np.zeros(len(self.amplitude))
        self.period = float(period)
        self.omega = 2.0 * math.pi / self.period
        self.axis_extent = np.abs(self.amplitude)
        self.max_displacement = float(np.linalg.norm(self.amplitude))
        self.max_speed = self.max_displacement * self.omega
        self.initial_offset = self.amplitude * np.sin(self.phase)
        self.reset(None)

    def reset(self, rng: np.random.Generator | None) -> None:
        """Back to time 0 (the generator is not used: a periodic motion is the same every episode)."""
        self._steps = 0
        self.time = 0.0
        self._update()

    def advance(self, dt: float) -> None:
        """One control step of ``dt`` seconds (time is steps x dt, not a running sum)."""
        self._steps += 1
        self.time = self._steps * dt
        self._update()

    def _update(self) -> None:
        angle = self.omega * self.time + self.phase
        self.offset = self.amplitude * np.sin(angle)
        self.velocity = self.amplitude * self.omega * np.cos(angle)

    def sweep(self) -> tuple[np.ndarray, float]:
        """Offsets of :data:`SWEEP_SAMPLES` poses over one period, and the slack (the farthest any
        pose lies from the nearest sample: the top speed times half the sampling interval)."""
        t = np.arange(SWEEP_SAMPLES)[:, None] * (self.period / SWEEP_SAMPLES)
        offsets = self.amplitude * np.sin(self.omega * t + self.phase)
        return offsets, self.max_speed * self.period / (2 * SWEEP_SAMPLES)


class BoundedDrift:
    """A random drift inside a ball of ``radius`` about the declared pose, at most ``max_speed``
    (task units per second): straight segments from the declared pose to waypoints drawn
    uniformly in the ball, each at a speed drawn uniformly in ``[max_speed / 2, max_speed]``.
    The velocity is the current segment's (what the next step moves by, over ``dt``)."""

    kind = "drift"

    def __init__(self, max_speed: float, radius: float, dim: int) -> None:
        self.dim = dim
        self.radius = float(radius)
        self.max_speed = float(max_speed)
        self.axis_extent = np.full(dim, self.radius)
        self.max_displacement = self.radius
        self.initial_offset = np.zeros(dim)
        self._rng: np.random.Generator | None = None
        self.offset, self.velocity = np.zeros(dim), np.zeros(dim)

    def reset(self, rng: np.random.Generator | None) -> None:
        """Back to the declared pose, with ``rng`` drawing this episode's waypoints and speeds."""
        if rng is None:
            raise ValueError("a drift needs a random generator at reset (the environment seeds one per episode)")
        self._rng = rng
        self.offset = np.zeros(self.dim)
        self._next_segment()

    def _next_segment(self) -> None:
        assert self._rng is not None
        direction = self._rng.standard_normal(self.dim)
        direction /= max(float(np.linalg.norm(direction)), 1e-12)
        self._waypoint = direction * self.radius * float(self._rng.uniform()) ** (1.0 / self.dim)
        self._speed = self.max_speed * float(self._rng.uniform(0.5, 1.0))
        self._set_velocity()

    def _set_velocity(self) -> None:
        to = self._waypoint - self.offset
        length = float(np.linalg.norm(to))
        self.velocity = to * (self._speed / length) if length > 0.0 else np.zeros(self.dim)

    def advance(self, dt: float) -> None:
        """Move ``speed x dt`` along the segment; at its waypoint, stop there and draw the next."""
        if self._rng is None:
            raise ValueError("advance() before reset(): a drift needs its episode's generator")
        to = self._waypoint - self.offset
        if float(np.linalg.norm(to)) <= self._speed * dt:
            self.offset = self._waypoint.copy()
            self._next_segment()
        else:
            self.offset = self.offset + self.velocity * dt
            self._set_velocity()

    def sweep(self) -> tuple[np.ndarray, float]:
        """The declared pose grown by the radius: the ball of offsets, exactly."""
        return np.zeros((1, self.dim)), self.radius


Trajectory = PeriodicMotion | BoundedDrift
"""A motion the environment steps: ``reset(rng)``, ``advance(dt)``, ``offset``, ``velocity``."""

__all__ = ["SWEEP_SAMPLES", "BoundedDrift", "PeriodicMotion", "Trajectory"]
