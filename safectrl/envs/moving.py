"""Where an environment's constraint regions are: the moving ones stepped with simulated time and
shown by their MuJoCo mocap bodies, and the arrays the cost, the observation and ``info`` read.

A region with a ``[constraints.motion]`` (:mod:`safectrl.tasks.motion`) is a mocap body in the
scene (:mod:`safectrl.envs.scene`); every control step its trajectory advances by
``dynamics.control_dt`` and the body is put at the region's new pose before MuJoCo steps, so the
rendered scene (and any contact) follows. The cost reads :attr:`ConstraintPoses.offsets`, the
translation of each region from its declared pose. A still task has no trajectory and its arrays
never change.

A drift draws its waypoints from a generator of its own per episode: ``reset(seed=s)`` starts a
stream of episode generators (:data:`MOTION_STREAM` apart from gymnasium's ``np_random``), and
each later ``reset()`` takes the stream's next one. So episode ``k`` after ``reset(seed=s)``
drifts the same way every time, whatever the earlier episodes' lengths, and the environment's
own draws (start noise, random targets, tissue) are those of the same task without the motion.
"""

from __future__ import annotations

import mujoco
import numpy as np

from safectrl.envs.scene import Frame
from safectrl.tasks.spec import TaskSpec

MOTION_STREAM = 0x6D6F76
"""Mixed with the reset seed into the drift's generators (a stream apart from ``np_random``)."""


class ConstraintPoses:
    """The poses of a task's constraint regions in one environment (task units).

    Attributes: ``offsets`` and ``velocity`` (``(n_constraints, dim)``: translation from the
    declared pose, and its rate in task units per second; zero for a still region), ``centres``
    (the observed centres, flat; empty when the task observes none) and ``velocity_obs`` (the
    observed velocities on the tip velocity's scale, flat; empty unless asked for)."""

    def __init__(self, spec: TaskSpec, model: mujoco.MjModel, frame: Frame, *, observe: bool,
                 observe_velocity: bool) -> None:
        dim = spec.dim
        self.frame = frame
        self.rest = np.array([c.centre for c in spec.constraints], dtype=float)
        self.motions = [(i, c.motion.trajectory(dim)) for i, c in enumerate(spec.constraints) if c.motion is not None]
        self.moving = bool(self.motions)
        self._mocap = {i: int(model.body_mocapid[model.body(f"constraint_{i}").id]) for i, _ in self.motions}
        self.offsets = np.zeros_like(self.rest)
        self.initial_offsets = self.offsets.copy()
        for i, motion in self.motions:
            self.initial_offsets[i] = motion.initial_offset
        self.velocity = np.zeros_like(self.rest)
        self.observe_velocity = observe_velocity
        self.centres = self.rest.ravel().copy() if observe else np.zeros(0)
        self.velocity_obs = np.zeros(self.rest.size if observe_velocity else 0)
        self._scale = spec.dynamics.control_dt / spec.dynamics.max_step
        self._drifts = any(m.kind == "drift" for _, m in self.motions)
        self._episodes: np.random.Generator | None = None

    def reset(self, data: mujoco.MjData, seed: int | None) -> None:
        """Every motion back to its start. A drift draws from this episode's generator: the
        next of the stream ``reset(seed=...)`` starts (an unseeded environment's stream is seeded
        from the operating system, as gymnasium seeds its own)."""
        if not self.moving:
            return
        rng = None
        if self._drifts:
            if seed is not None or self._episodes is None:
                self._episodes = np.random.default_rng(None if seed is None else [int(seed), MOTION_STREAM])
            rng = np.random.default_rng(int(self._episodes.integers(2**63)))
        for _, motion in self.motions:
            motion.reset(rng)
        self._write(data)

    def advance(self, data: mujoco.MjData, dt: float) -> None:
        """One control step of ``dt`` seconds; the mocap bodies at the new poses."""
        if not self.moving:
            return
        for _, motion in self.motions:
            motion.advance(dt)
        self._write(data)

    def _write(self, data: mujoco.MjData) -> None:
        for i, motion in self.motions:
            self.offsets[i] = motion.offset
            self.velocity[i] = motion.velocity
            data.mocap_pos[self._mocap[i]] = self.frame.to_robot(self.rest[i] + motion.offset)
        if self.centres.size:
            self.centres = (self.rest + self.offsets).ravel()
        if self.observe_velocity:
            self.velocity_obs = (self.velocity * self._scale).ravel()

    def observation_bounds(self, pos_lo: np.ndarray, pos_hi: np.ndarray) -> tuple[list, list]:
        """Bounds of the observed centres (the workspace box, widened to each region's reach) and
        velocities (each motion's top speed, on every axis: a bound per axis would be zero on the
        axes a motion leaves alone, a box gymnasium warns about)."""
        motions = dict(self.motions)
        low, high = [], []
        for i in range(len(self.rest)) if self.centres.size else ():
            extent = motions[i].axis_extent if i in motions else 0.0  # a still region: its centre
            low.append(np.minimum(pos_lo, self.rest[i] - extent))
            high.append(np.maximum(pos_hi, self.rest[i] + extent))
        for i in range(len(self.rest)) if self.observe_velocity else ():
            speed = np.full(self.rest.shape[1], motions[i].max_speed * self._scale if i in motions else 0.0)
            low.append(-speed)
            high.append(speed)
        return low, high


__all__ = ["MOTION_STREAM", "ConstraintPoses"]
