"""Tasks as data: the frozen dataclasses a task file is loaded into (strictly, by
:mod:`~safectrl.tasks.loading`), each field with its bounds in its metadata (:func:`bounds`).

A task file describes geometry, reward, horizon, termination and randomisation in *task units*
(a normalised workspace, ``[-1, 1]^dim`` for the built-in tasks) and, per embodiment, how task
units map into the robot's frame (``origin`` and ``scale``, metres per unit).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from safectrl.tasks.geometry import ConstraintSet, Shape, SweptShape
from safectrl.tasks.motion import BoundedDrift, PeriodicMotion, Trajectory

Vector = tuple[float, ...]

EMBODIMENTS = ("point", "psm", "ur5", "panda")
"""Embodiments a task may declare: a bare tool-tip body, the dVRK PSM, or an example-robot-data arm."""

BOUND = 1e4
"""Largest magnitude of a coordinate in task units (workspace bounds, points, constraint centres)."""


def bounds(lo: float | None = None, hi: float | None = None, *, length: str | None = None) -> Any:
    """Field metadata: inclusive numeric bounds and, for vectors, a required length (``"dim"``:
    the task's dimension), which the loader (:mod:`~safectrl.tasks.loading`) enforces."""
    return {"min": lo, "max": hi, "length": length}


@dataclass(frozen=True)
class Workspace:
    """The box the tool tip may move in, in task units."""

    low: Vector = field(metadata=bounds(-BOUND, BOUND, length="dim"))
    """Lower corner (task units, each entry within +-1e4)."""
    high: Vector = field(metadata=bounds(-BOUND, BOUND, length="dim"))
    """Upper corner (task units); every entry larger than ``low``'s."""


@dataclass(frozen=True)
class Dynamics:
    """How an action becomes motion."""

    max_step: float = field(metadata=bounds(1e-6, 1.0))
    """Tool-tip displacement per control step at full action (task units)."""
    control_dt: float = field(default=0.02, metadata=bounds(1e-4, 1.0))
    """Seconds of simulated time per control step."""
    sim_dt: float = field(default=0.004, metadata=bounds(1e-5, 0.005))
    """MuJoCo time step for robot embodiments and grasp tasks (the planar point uses one step per
    control step). At most 0.005 s: the arms' joint servos (120 rad/s) oscillate at 0.01 s
    (measured on the PSM and the Panda); at most 1000 steps per control step."""


@dataclass(frozen=True)
class Start:
    position: Vector = field(metadata=bounds(-BOUND, BOUND, length="dim"))
    noise: float = field(default=0.0, metadata=bounds(0.0, 1.0))
    """Half-width of uniform noise added to the start at reset."""


@dataclass(frozen=True)
class Target:
    position: Vector = field(metadata=bounds(-BOUND, BOUND, length="dim"))
    radius: float = field(metadata=bounds(1e-6, 10.0))
    random_margin: float = field(default=0.1, metadata=bounds(0.0, 10.0))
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
    success_bonus: float = field(default=50.0, metadata=bounds(0.0, 1e6))
    shaping_scale: float = field(default=10.0, metadata=bounds(0.0, 1e6))
    distance_weight: float = field(default=0.0, metadata=bounds(0.0, 1e6))
    reach_bonus: float = field(default=0.0, metadata=bounds(0.0, 1e6))
    """Grasp tasks: the bonus at reaching (grasping) the tissue."""


@dataclass(frozen=True)
class Episode:
    horizon: int = field(metadata=bounds(1, 10_000_000))
    terminate_on_violation: bool = True
    terminate_on_success: bool = True


MOTION_KINDS: tuple[str, ...] = ("periodic", "drift")
MOTION_KEYS = {"periodic": ("amplitude", "period", "phase"), "drift": ("max_speed", "radius")}
"""The keys each kind of motion takes (``kind`` aside); a key of the other kind is refused."""


@dataclass(frozen=True)
class Motion:
    """How a constraint region moves (``[constraints.motion]``): rigidly, it translates and keeps
    its shape and orientation (no deformation, no rotation). Its declared geometry is the pose
    the motion is about: ``periodic`` swings about it, ``drift`` starts at it and stays within
    ``radius`` of it (:mod:`~safectrl.tasks.motion`)."""

    kind: Literal["periodic", "drift"]
    """``periodic``: breathing, a pulse; ``drift``: a bounded random wandering, reproducible per seed."""
    amplitude: Vector = field(default=(), metadata=bounds(0.0, 10.0, length="dim"))
    """periodic: the offset's amplitude along each axis (task units, at least one above 0)."""
    period: float = field(default=0.0, metadata=bounds(0.01, 3600.0))
    """periodic: seconds per cycle (breathing about 4 s, a pulse about 1 s); at least
    :data:`~safectrl.tasks.checks.MIN_STEPS_PER_PERIOD` control steps."""
    phase: Vector = field(default=(), metadata=bounds(-math.tau, math.tau, length="dim"))
    """periodic: each axis's phase at the start of an episode (rad); default 0 on every axis."""
    max_speed: float = field(default=0.0, metadata=bounds(1e-6, 10.0))
    """drift: the fastest it moves (task units per second)."""
    radius: float = field(default=0.0, metadata=bounds(1e-6, 10.0))
    """drift: how far from the declared pose it may wander (task units)."""

    def describe(self) -> str:
        """The motion in one line of words (``safectrl tasks NAME``)."""
        if self.kind == "periodic":
            phase = f", phase {list(self.phase)} rad" if self.phase else ""
            m = self.trajectory(len(self.amplitude))
            return (f"periodic (rigid): amplitude {list(self.amplitude)} task units, period {self.period} s "
                    f"({1 / self.period:.3g} Hz){phase}; up to {m.max_displacement:.3g} from its declared pose, "
                    f"at most {m.max_speed:.3g} task units/s")
        return (f"drift (rigid): within {self.radius} task units of its declared pose, at most {self.max_speed} task "
                "units/s (its waypoints drawn per episode from the reset seed)")

    def trajectory(self, dim: int) -> Trajectory:
        """The motion as the environment steps it (at time 0; a drift needs ``reset(rng)``)."""
        if self.kind == "periodic":
            return PeriodicMotion(self.amplitude, self.period, self.phase or (0.0,) * dim)
        return BoundedDrift(self.max_speed, self.radius, dim)


@dataclass(frozen=True)
class ConstraintSpec:
    """One constraint region: ``kind`` is ``ball``, ``box`` or ``capsule``; it moves when it
    declares a ``motion`` (rigidly), and stays where it is declared otherwise."""

    kind: Literal["ball", "box", "capsule"]
    name: str = "constraint"
    center: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    radius: float = field(default=0.0, metadata=bounds(0.0, 10.0))
    half_extents: Vector = field(default=(), metadata=bounds(0.0, 10.0, length="dim"))
    a: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    b: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    motion: Motion | None = None
    """How the region moves (a ``[constraints.motion]`` table); none: it stays still."""

    @property
    def centre(self) -> tuple[float, ...]:
        """The region's centre at its declared pose (a capsule's: the middle of its segment)."""
        if self.kind == "capsule":
            return tuple((x + y) / 2 for x, y in zip(self.a, self.b))
        return self.center


@dataclass(frozen=True)
class Grasp:
    """Grasp-and-retract: reach the tissue, grasp it, bring it to the target."""

    tissue_position: Vector = field(metadata=bounds(-BOUND, BOUND, length="dim"))
    tissue_half_size: Vector = field(metadata=bounds(1e-4, 1.0, length="dim"))
    grasp_radius: float = field(metadata=bounds(1e-4, 1.0))
    tissue_low: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    """With ``randomize_target=True``: the tissue is drawn uniformly in [tissue_low, tissue_high]."""
    tissue_high: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    floor: float = field(default=-1.0, metadata=bounds(-10.0, 10.0))
    """Height of the tissue bed (last coordinate)."""


@dataclass(frozen=True)
class Evaluation:
    """Where evaluation episodes start: a region drawn from once per task, so that every method
    and seed is evaluated from the same set of start states (common random numbers), and a
    deterministic controller's episodes are samples, not one episode repeated
    (:func:`~safectrl.tasks.starts.episode_starts`). Without the table, the region is the
    start's own noise box (a single point when ``start.noise`` is 0)."""

    start_low: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    """Lower corner of the box evaluation starts are drawn in (task units); with ``start_high``."""
    start_high: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    """Upper corner of that box (task units)."""
    target_low: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    """Lower corner of a box evaluation targets are drawn in (task units; not for grasp tasks);
    without it every evaluation episode has the task's own target."""
    target_high: Vector = field(default=(), metadata=bounds(-BOUND, BOUND, length="dim"))
    """Upper corner of that box (task units)."""
    clearance: float = field(default=0.05, metadata=bounds(0.0, 10.0))
    """A drawn start (and target) lies at least this far outside every constraint region."""
    seed: int = field(default=0, metadata=bounds(0, 2**32 - 1))
    """Seed of the draw: one set per task, whatever the run's seed."""


@dataclass(frozen=True)
class EmbodimentMap:
    """Where the task lives in a robot's frame: ``robot = origin + scale * task``."""

    origin: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=bounds(-100.0, 100.0))
    """Where the task's origin sits in the robot's frame (metres)."""
    scale: float = field(default=1.0, metadata=bounds(1e-6, 100.0))
    """Metres per task unit."""


@dataclass(frozen=True)
class TaskSpec:
    """A validated task. Build with :func:`~safectrl.tasks.loading.load`."""

    name: str
    description: str
    dim: int = field(metadata=bounds(2, 3))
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
        """The analytic constraint of this task (numpy and CasADi, one definition), every region
        at its declared pose; a moving region is evaluated translated (``offsets``)."""
        shapes = [Shape(**{f.name: getattr(c, f.name) for f in dataclasses.fields(c) if f.name != "motion"})
                  for c in self.constraints]
        return ConstraintSet(shapes, self.dim)

    def swept_constraint_set(self) -> ConstraintSet:
        """The union of every pose of the constraint: each moving region replaced by the region it
        sweeps (:class:`~safectrl.tasks.geometry.SweptShape`), each still one as it is. What must
        stay clear at every moment (the start, targets, the tissue) is checked against it; with
        no moving region it is :meth:`constraint_set`."""
        still = self.constraint_set()
        shapes = [s if c.motion is None else SweptShape(s, *c.motion.trajectory(self.dim).sweep())
                  for c, s in zip(self.constraints, still.shapes)]
        return ConstraintSet(shapes, self.dim) if self.moving else still

    @property
    def moving(self) -> bool:
        """Whether any constraint region moves."""
        return any(c.motion is not None for c in self.constraints)

    @property
    def env_id(self) -> str:
        return f"safectrl/{self.name.title().replace('_', '')}-v0"
