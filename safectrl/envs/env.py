"""The tasks as gymnasium environments, simulated in MuJoCo, with a cost signal.

    >>> import gymnasium, safectrl
    >>> env = gymnasium.make("safectrl/Circumnavigation-v0")            # point embodiment
    >>> env = gymnasium.make("safectrl/Navigation-v0", embodiment="psm")  # the full PSM
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> info["cost"], info["constraint_distance"], info["is_success"]

The action is the tool-tip velocity in task units, scaled to ``[-1, 1]`` per axis: full action
moves the tip by ``task.dynamics.max_step`` per control step along that axis. Finite
out-of-range actions are clipped to ``[-1, 1]`` (whatever their size); a NaN or infinite action,
one of the wrong shape, or one that is not real numbers (strings, complex numbers, booleans,
Python objects) raises :class:`~safectrl.errors.ActionError` (a ``ValueError``) and leaves the
simulation untouched, as does ``step`` before the first ``reset``. The tip never leaves the
workspace box: the commanded position is clipped to it.

``reset(options=...)`` takes a dict with ``"start"`` and/or ``"target"`` (task units): each must
be ``dim`` finite numbers inside the workspace and outside every constraint region, else a
:class:`~safectrl.errors.TaskError` names the option (an options value that is not a dict, or
an unknown key, is a :class:`~safectrl.errors.ConfigError`).

Observation (task units), in this order (:func:`observation_layout` names the slices):

1. ``tip_position``, ``tip_velocity`` (displacement over the last control step as a fraction of
   ``dynamics.max_step``), ``target``;
2. ``constraints.<name>.position``: the current centre of each constraint region (a capsule's:
   the middle of its segment), in 3-D tasks, in tasks with a moving region, and with
   ``observe_constraint_velocity``; what an endoscope would show;
3. ``constraints.<name>.velocity``: with ``observe_constraint_velocity=True`` only, each region's
   velocity on the tip velocity's scale (task units per control step over ``dynamics.max_step``;
   zero for a still region);
4. grasp tasks: ``tissue_position`` and ``grasped`` (0 or 1).

A still task's observation is what it was before regions could move: no entry is added.

A region that declares a motion (``[constraints.motion]``, :mod:`safectrl.tasks.motion`) is a
MuJoCo mocap body, moved every control step by ``dynamics.control_dt`` of simulated time (so the
rendered scene follows it); the cost, ``constraint_distance``, termination and ``info`` follow it
too, through the analytic constraint translated by the current offset. The motion is rigid: the
region translates and keeps its shape.

``info`` of every step: ``cost`` (1.0 on violation, else 0.0), ``constraint_distance`` (signed
distance of the tool tip to the constraint, negative inside), ``is_success``, ``violation``,
``tip_position``, ``distance_to_goal``, ``grasped``, ``constraint_position`` and
``constraint_velocity`` (``(n_constraints, dim)``: each region's centre, task units, and velocity,
task units per second; a still region's velocity is zero), and the reward terms
``reward_success``, ``reward_shaping``, ``reward_distance``, ``reward_reach``, which sum to the reward.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any, SupportsFloat

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from safectrl import tasks as _tasks
from safectrl.envs.embodiments import make_embodiment
from safectrl.errors import ActionError, ConfigError, ModelError, TaskError
from safectrl.envs.inputs import check_reset_options, real_vector, short
from safectrl.envs.moving import ConstraintPoses
from safectrl.envs.scene import Frame, build_scene
from safectrl.tasks.geodesic import GeodesicField
from safectrl.tasks.spec import REWARD_MODES, TaskSpec

REWARD_TERMS = ("reward_success", "reward_shaping", "reward_distance", "reward_reach")
REACH_TOLERANCE = 0.25
"""A robot must put the tool tip within this fraction of ``dynamics.max_step`` of the start at reset."""

MAX_FRAME = 1280
"""Largest rendered frame side in pixels (the scene's offscreen buffer, :mod:`safectrl.envs.scene`)."""

_F64 = np.dtype(np.float64)


def _check_arguments(spec: TaskSpec, embodiment: str, reward_mode: str | None, render_mode: str | None, width: Any,
                     height: Any) -> None:
    """Refuse an embodiment the task does not declare, an unknown reward or render mode, and a
    frame size that is not a whole number of pixels in ``1..MAX_FRAME``."""
    if embodiment not in spec.embodiments:
        raise TaskError(
            f"task {spec.name!r} does not declare embodiment {embodiment!r}; "
            f"it declares: {', '.join(spec.embodiments)} (add an [embodiments.{embodiment}] table to its file)"
        )
    if reward_mode not in (None, *REWARD_MODES):
        raise TaskError(f"reward_mode {reward_mode!r} is not one of {', '.join(map(repr, REWARD_MODES))}")
    if render_mode not in (None, "rgb_array"):
        raise TaskError(f"render_mode {render_mode!r} is not supported; use None or 'rgb_array'")
    for name, size in (("width", width), ("height", height)):
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 1 <= size <= MAX_FRAME:
            raise ConfigError(f"{name}={size!r}: the rendered frame's {name} must be an integer in 1..{MAX_FRAME} "
                              "pixels")

class SafeCtrlEnv(gymnasium.Env):
    """One task on one embodiment. See the module docstring for spaces, reward and ``info``.

    Args:
        task: a built-in task name, a path to a task TOML file, or a :class:`TaskSpec`.
        embodiment: ``"point"``, ``"psm"``, ``"ur5"`` or ``"panda"`` (those the task declares);
            default: the task's ``default_embodiment``.
        randomize_target: draw the target uniformly in the workspace at each reset, clear of the
            constraints by ``target.random_margin`` (grasp tasks: draw the tissue position in
            ``[grasp.tissue_low, grasp.tissue_high]``). The guiding policy trains this way.
        reward_mode: override the task's ``reward.mode`` (``"sparse"``, ``"shaped"``, ``"dense"``,
            ``"geodesic"``: shaped with the distance around the constraints,
            :class:`~safectrl.tasks.geodesic.GeodesicField`; two-dimensional tasks).
        render_mode: ``None`` or ``"rgb_array"`` (offscreen; set ``MUJOCO_GL=egl`` headless).
        observe_constraint_velocity: add each constraint region's velocity to the observation
            (and its position, if the task does not observe it already); default off.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str | TaskSpec = "circumnavigation",
        embodiment: str | None = None,
        randomize_target: bool = False,
        reward_mode: str | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        observe_constraint_velocity: bool = False,
    ) -> None:
        self.task = task if isinstance(task, TaskSpec) else _tasks.load(task)
        spec = self.task
        self.embodiment_name = embodiment or spec.default_embodiment
        _check_arguments(spec, self.embodiment_name, reward_mode, render_mode, width, height)
        for name, flag in (("randomize_target", randomize_target),
                           ("observe_constraint_velocity", observe_constraint_velocity)):
            if not isinstance(flag, (bool, np.bool_)):  # bool("no") is True
                raise ConfigError(f"{name}={flag!r}: expected True or False")
        self.observe_constraint_velocity = bool(observe_constraint_velocity)
        self.reward_mode = reward_mode or spec.reward.mode
        self._geodesic = GeodesicField(spec) if self.reward_mode == "geodesic" else None
        self.randomize_target = bool(randomize_target)
        self.render_mode = render_mode
        self._size = (int(height), int(width))
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / spec.dynamics.control_dt))}

        dim = self.dim = spec.dim
        self.frame = Frame.of(spec.embodiments[self.embodiment_name], dim)
        planar_point = self.embodiment_name == "point" and spec.grasp is None
        substeps = 1 if planar_point else max(1, int(round(spec.dynamics.control_dt / spec.dynamics.sim_dt)))
        self.body = make_embodiment(self.embodiment_name, self.frame, substeps)
        self.model = self._build_model(substeps)
        self.data = mujoco.MjData(self.model)
        self.body.bind(self.model, self.data)
        self._find_ids()

        self.constraints = spec.constraint_set()  # every region at its declared pose
        self._swept = spec.swept_constraint_set() if spec.moving else self.constraints
        self._low = np.array(spec.workspace.low)
        self._high = np.array(spec.workspace.high)
        self._max_step = spec.dynamics.max_step
        self._inv_max_step = 1.0 / spec.dynamics.max_step
        self._action_shape = (dim,)
        self._dt = spec.dynamics.control_dt
        self.observation_layout = observation_layout(spec, self.observe_constraint_velocity)
        observed = f"constraints.{spec.constraints[0].name}.position" in self.observation_layout
        self.poses = ConstraintPoses(spec, self.model, self.frame, observe=observed,
                                     observe_velocity=self.observe_constraint_velocity)
        self._moving = self.poses.moving  # read every step: a still task's step does what it always did
        obs_dim = max(s.stop for s in self.observation_layout.values())
        self.action_space = spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32)
        self.observation_space = self._observation_box(obs_dim)
        self._renderer: mujoco.Renderer | None = None
        self._target = np.array(spec.target.position)
        self._p = np.array(spec.start.position)
        self._p_ref = self._p.copy()
        self._v = np.zeros(dim)
        self._t = 0
        self._grasped = False
        self._d_prev = 0.0
        self._tissue = np.zeros(0)
        self._needs_reset = True

    def _build_model(self, substeps: int) -> mujoco.MjModel:
        """The task's scene with the embodiment in it (and for a grasp task the weld that holds a
        grasped tissue to the tip), compiled, ``substeps`` MuJoCo steps a control step; a geometry
        MuJoCo refuses is a TaskError naming the task file."""
        spec = self.task
        scene = build_scene(spec, self.frame, self.body.base_spec(), top_view=self.embodiment_name == "point")
        self.body.add_to(scene, radius=0.03 * self.frame.scale)
        if spec.grasp is not None:
            weld = scene.add_equality(name="grasp", type=mujoco.mjtEq.mjEQ_WELD, name1=self.body.tip_body,
                                      name2="tissue")
            weld.objtype = mujoco.mjtObj.mjOBJ_BODY
            weld.active = False
        try:
            model = scene.compile()
        except ValueError as exc:  # MuJoCo refuses the geometry (sizes or masses too small, ...)
            raise TaskError(f"{spec.source}: MuJoCo cannot build the scene of task {spec.name!r} on embodiment "
                            f"{self.embodiment_name!r} ({str(exc).strip()}); check the sizes in the task file and "
                            f"[embodiments.{self.embodiment_name}] scale") from None
        model.opt.timestep = spec.dynamics.control_dt / substeps
        if spec.grasp is not None:
            # Island sleeping: the tissue at rest on its bed is not simulated until something
            # touches it or the grasp weld wakes it (measured: the same motion, 20% faster).
            model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
        return model

    def _find_ids(self) -> None:
        """The model's ids an episode reads and writes: the target's mocap body and, for a grasp
        task, the tissue's free joint, the grasp weld, the tip's and the tissue's bodies."""
        self._target_mocap = self.model.body_mocapid[self.model.body("target").id]
        if self.task.grasp is not None:
            self._tissue_qpos = int(self.model.jnt_qposadr[self.model.joint("tissue_free").id])
            self._tissue_dof = int(self.model.jnt_dofadr[self.model.joint("tissue_free").id])
            self._weld = self.model.equality("grasp").id
            self._tip_body_id = self.model.body(self.body.tip_body).id
            self._tissue_body_id = self.model.body("tissue").id

    def _observation_box(self, obs_dim: int) -> spaces.Box:
        """Positions within the workspace plus a margin, velocities within +-2 of full speed (robots:
        +-4, and their observation is clipped to the box: a servo can overshoot for a step)."""
        margin = 0.5
        speed = 2.0 if self.body.exact else 4.0
        pos_lo, pos_hi = self._low - margin, self._high + margin
        low = [pos_lo, np.full(self.dim, -speed), pos_lo]
        high = [pos_hi, np.full(self.dim, speed), pos_hi]
        more_low, more_high = self.poses.observation_bounds(pos_lo, pos_hi)
        low += more_low
        high += more_high
        if self.task.grasp is not None:  # a grasped tissue hangs at most grasp_radius off the tip
            reach = self.task.grasp.grasp_radius + max(self.task.grasp.tissue_half_size)
            low += [pos_lo - reach, [0.0]]
            high += [pos_hi + reach, [1.0]]
        box = spaces.Box(np.concatenate(low), np.concatenate(high), dtype=np.float64)
        assert box.shape == (obs_dim,)
        self._obs_low, self._obs_high = box.low.astype(np.float64), box.high.astype(np.float64)
        return box

    # ------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. ``options`` may hold ``"start"`` and ``"target"`` (task units) to set
        them; each is checked (see the module docstring) before anything is simulated."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ConfigError(f"reset seed {short(seed)}: expected an integer >= 0 or None")
        super().reset(seed=None if seed is None else int(seed))  # gymnasium takes a python int only
        chosen = check_reset_options(options, self.task, self.constraints, self._low, self._high,
                                     self.poses.initial_offsets if self.poses.moving else None)
        spec = self.task
        start = chosen.get("start")
        if start is None:
            start = np.array(spec.start.position)
            if spec.start.noise > 0:  # kept inside the workspace; the task file keeps it clear of the constraints
                start = start + self.np_random.uniform(-spec.start.noise, spec.start.noise, size=self.dim)
                start = np.minimum(np.maximum(start, self._low), self._high)
        if "target" in chosen:
            target = chosen["target"]
        elif self.randomize_target and spec.grasp is None:
            target = self._draw_target(start)
        else:
            target = np.array(spec.target.position)
        mujoco.mj_resetData(self.model, self.data)
        self._target = target
        self.data.mocap_pos[self._target_mocap] = self.frame.to_robot(target)
        if spec.grasp is not None:
            tissue = np.array(spec.grasp.tissue_position)
            if self.randomize_target and spec.grasp.tissue_low:
                tissue = self.np_random.uniform(spec.grasp.tissue_low, spec.grasp.tissue_high)
            self.data.qpos[self._tissue_qpos:self._tissue_qpos + 3] = self.frame.to_robot(tissue)
            self.data.qpos[self._tissue_qpos + 3:self._tissue_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
            self.data.eq_active[self._weld] = 0
        self.poses.reset(self.data, seed)  # draws nothing from np_random: a still twin draws the same starts
        self.body.reset(self.model, self.data, start)
        mujoco.mj_forward(self.model, self.data)
        self._p = self.body.tip(self.data)
        if not self.body.exact and np.abs(self._p - start).max() > REACH_TOLERANCE * self._max_step:
            self._needs_reset = True
            m = spec.embodiments[self.embodiment_name]
            raise TaskError(f"{spec.source}: embodiment {self.embodiment_name!r} cannot put the tool tip at the start "
                            f"{np.round(start, 6).tolist()} (it reached {np.round(self._p, 6).tolist()}, task units): "
                            f"the start is out of the robot's reach with [embodiments.{self.embodiment_name}] "
                            f"origin={list(m.origin)}, scale={m.scale}; move the origin or lower the scale")
        self._tissue = self.tissue_position() if spec.grasp is not None else np.zeros(0)
        self._p_ref = self._p.copy()
        self._v = np.zeros(self.dim)
        self._t = 0
        self._grasped = False
        self._d_prev = self._goal_distance()
        if self._geodesic is not None:
            self._geodesic.set_target(target)
            self._g_prev = self._geodesic(self._p)
        self._needs_reset = False
        return self._obs(), self._info(False, False, dict.fromkeys(REWARD_TERMS, 0.0))

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Advance one control step; returns ``(obs, reward, terminated, truncated, info)``.

        ``action`` is clipped to ``[-1, 1]``; a non-finite or non-numeric one, or ``step`` before
        ``reset``, raises :class:`~safectrl.errors.ActionError` and nothing is simulated.
        """
        if self._needs_reset:
            raise ActionError("step() was called before reset(): the episode has no start yet, nothing was "
                              "simulated. Call env.reset(seed=...) first.")
        a = action
        if type(a) is not np.ndarray or a.dtype != _F64 or a.shape != self._action_shape:
            a = real_vector(action, self.dim, lambda problem: ActionError(
                f"action {problem}; the simulation was not stepped. Give {self.dim} finite numbers in [-1, 1] "
                "(the tool-tip velocity)"))
        elif not all(map(math.isfinite, a.tolist())):  # one cheap test, no arithmetic that could overflow
            real_vector(a, self.dim, lambda problem: ActionError(
                f"action {problem}; the simulation was not stepped. Give finite values in [-1, 1]."))
        p_des = np.minimum(np.maximum(a, -1.0), 1.0)
        p_des *= self._max_step
        p_des += self._p_ref
        np.minimum(np.maximum(p_des, self._low, out=p_des), self._high, out=p_des)
        p_before = self._p
        if self._moving:  # the regions' poses at the end of this step, set before MuJoCo steps
            self.poses.advance(self.data, self._dt)
        self.body.step(self.model, self.data, p_des, self._dt)
        p = self._p = self.body.tip(self.data)
        if self.task.grasp is not None:
            self._tissue = self.tissue_position()
        self._v = (p - p_before) * self._inv_max_step
        if self.body.exact:
            self._p_ref = p
        else:  # the reference follows the command; it re-syncs if the tip could not follow (a limit)
            self._p_ref = p_des if np.abs(p_des - p).max() < 2.0 * self._max_step else p
        self._t += 1

        spec = self.task
        distance = self.constraints.point_distance(p, self.poses.offsets if self._moving else None)
        violation = distance < 0.0
        terms = dict.fromkeys(REWARD_TERMS, 0.0)
        if spec.grasp is not None and not self._grasped and not violation:
            if self._try_grasp(p, self._tissue):
                terms["reward_reach"] = spec.reward.reach_bonus
                self._d_prev = self._goal_distance()
        d_goal = self._goal_distance()
        success = (not violation) and self._succeeded(d_goal)
        if success:
            terms["reward_success"] = spec.reward.success_bonus
        if self.reward_mode == "shaped":
            terms["reward_shaping"] = spec.reward.shaping_scale * (self._d_prev - d_goal)
        elif self.reward_mode == "dense":
            terms["reward_distance"] = -spec.reward.distance_weight * d_goal
        elif self._geodesic is not None:
            g_now = self._geodesic(p)
            terms["reward_shaping"] = spec.reward.shaping_scale * (self._g_prev - g_now)
            self._g_prev = g_now
        self._d_prev = d_goal
        reward = sum(terms.values())
        terminated = ((violation and spec.episode.terminate_on_violation)
                      or (success and spec.episode.terminate_on_success))
        truncated = (not terminated) and self._t >= spec.episode.horizon
        info = self._info(violation, success, terms, distance, d_goal)
        return self._obs(), reward, terminated, truncated, info

    # ------------------------------------------------------------------------------------------
    def _goal_distance(self) -> float:
        if self.task.grasp is None:
            d = self._p - self._target
        elif not self._grasped:
            d = self._p - self._tissue
        else:
            d = self._tissue - self._target
        return math.sqrt(d @ d)

    def _succeeded(self, d_goal: float) -> bool:
        if self.task.grasp is not None and not self._grasped:
            return False
        return d_goal <= self.task.target.radius

    def _try_grasp(self, p: np.ndarray, tissue: np.ndarray) -> bool:
        d = p - tissue
        if math.sqrt(d @ d) > self.task.grasp.grasp_radius:
            return False
        # Weld the tissue to the jaw tip at their current relative pose (the jaw closes on it).
        m, d = self.model, self.data
        x1, q1 = d.xpos[self._tip_body_id], d.xquat[self._tip_body_id]
        x2, q2 = d.xpos[self._tissue_body_id], d.xquat[self._tissue_body_id]
        rel_pos = d.xmat[self._tip_body_id].reshape(3, 3).T @ (x2 - x1)
        q1_inv = np.zeros(4)
        mujoco.mju_negQuat(q1_inv, q1)
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, q1_inv, q2)
        m.eq_data[self._weld, 0:3] = 0.0
        m.eq_data[self._weld, 3:6] = rel_pos
        m.eq_data[self._weld, 6:10] = rel_quat
        m.eq_data[self._weld, 10] = 1.0
        d.eq_active[self._weld] = 1
        self._grasped = True
        return True

    def tissue_position(self) -> np.ndarray:
        """The diseased tissue's centre in task units (grasp tasks only)."""
        return self.frame.to_task(self.data.qpos[self._tissue_qpos:self._tissue_qpos + 3])

    def _obs(self) -> np.ndarray:
        poses = self.poses
        parts = (self._p, self._v, self._target, poses.centres)
        if self.observe_constraint_velocity:
            parts += (poses.velocity_obs,)
        if self.task.grasp is not None:
            parts += (self._tissue, (float(self._grasped),))
        obs = np.concatenate(parts)
        if not self.body.exact:
            np.minimum(np.maximum(obs, self._obs_low, out=obs), self._obs_high, out=obs)
        return obs

    def _info(self, violation: bool, success: bool, terms: dict[str, float],
              distance: float | None = None, d_goal: float | None = None) -> dict[str, Any]:
        if distance is None:
            distance = self.constraints.point_distance(self._p, self.poses.offsets if self._moving else None)
        return {
            "cost": 1.0 if violation else 0.0,
            "constraint_distance": distance,
            "is_success": bool(success),
            "violation": bool(violation),
            "tip_position": self._p.copy(),
            "distance_to_goal": self._d_prev if d_goal is None else d_goal,
            "grasped": self._grasped,
            # fresh arrays: no two infos share one
            "constraint_position": self.poses.rest + self.poses.offsets if self._moving else self.poses.rest.copy(),
            "constraint_velocity": self.poses.velocity.copy(),
            **terms,
        }

    def _draw_target(self, start: np.ndarray) -> np.ndarray:
        r = self.task.target.radius
        for _ in range(10_000):
            target = self.np_random.uniform(self._low + r, self._high - r)
            if (float(self._swept.signed_distance(target)) >= self.task.target.random_margin
                    and np.linalg.norm(target - start) > 4 * r):
                return target
        raise TaskError(f"task {self.task.name!r}: no random target clear of the constraints by "
                        f"target.random_margin={self.task.target.random_margin}; lower it in the task file")

    # ------------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """An RGB frame (height, width, 3) from the scene's camera, with ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = self._make_renderer()
        self._renderer.update_scene(self.data, camera="view")
        return self._renderer.render()

    def _make_renderer(self) -> mujoco.Renderer:
        """mujoco's offscreen renderer; no OpenGL context (no display for GLFW, no EGL or OSMesa
        library) is a ModelError naming the back end and what to set, in one line: the warnings
        the back end gives on its way to failing are folded into it, not printed."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                renderer = mujoco.Renderer(self.model, *self._size)
            except Exception as exc:  # noqa: BLE001  (mujoco.FatalError, or the GL binding's own error)
                said = "; ".join(dict.fromkeys(str(w.message).strip() for w in caught))
                lines = str(exc).strip().splitlines()
                why = f"{type(exc).__name__}: {lines[0][:200]}" if lines else type(exc).__name__
                backend = os.environ.get("MUJOCO_GL") or "glfw, mujoco's default"
                raise ModelError(f"cannot render task {self.task.name!r}: no OpenGL context with MUJOCO_GL={backend} "
                                 f"({why}{'; ' + said if said else ''}); without a display set MUJOCO_GL=egl "
                                 "(a GPU's or Mesa's EGL) or MUJOCO_GL=osmesa, with the library installed") from None
        for w in caught:  # a renderer made: what its back end said is said as it would have been
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        return renderer

    def close(self) -> None:
        """Release the offscreen renderer, if one was made."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    @property
    def tip_position(self) -> np.ndarray:
        """Tool-tip position in task units."""
        return self._p.copy()

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    @property
    def constraint_offsets(self) -> np.ndarray:
        """Each constraint region's translation from its declared pose now, ``(n_constraints, dim)``
        (task units; zero for a still region): the ``offsets`` of
        :meth:`~safectrl.tasks.geometry.ConstraintSet.signed_distance`."""
        return self.poses.offsets.copy()


def observation_layout(spec: TaskSpec, observe_constraint_velocity: bool = False) -> dict[str, slice]:
    """Where each quantity sits in the observation of an environment of ``spec`` (see the module
    docstring), as names and slices, in order:

        >>> list(observation_layout(_tasks.load("circumnavigation")))
        ['tip_position', 'tip_velocity', 'target']
        >>> observation_layout(_tasks.load("breathing_circumnavigation"))["constraints.tumour.position"]
        slice(6, 8, None)
    """
    d = spec.dim
    parts = [("tip_position", d), ("tip_velocity", d), ("target", d)]
    if d == 3 or spec.moving or observe_constraint_velocity:
        parts += [(f"constraints.{c.name}.position", d) for c in spec.constraints]
    if observe_constraint_velocity:
        parts += [(f"constraints.{c.name}.velocity", d) for c in spec.constraints]
    if spec.grasp is not None:
        parts += [("tissue_position", d), ("grasped", 1)]
    layout, at = {}, 0
    for name, size in parts:
        layout[name] = slice(at, at + size)
        at += size
    return layout


def observation_dim(spec: TaskSpec) -> int:
    """The length of a task's observation (with the velocity observation off, the default), on
    every embodiment: what a planner sizes by, such as the replay buffers of the memory
    estimate, without building the environment."""
    return max(s.stop for s in observation_layout(spec).values())


class SafetyGymnasiumAdapter(gymnasium.Wrapper):
    """The Safety-Gymnasium / OmniSafe convention: ``step`` returns
    ``(obs, reward, cost, terminated, truncated, info)``, the cost as its own value."""

    def step(self, action: Any) -> tuple[Any, SupportsFloat, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info


def register_task(name_or_path: str) -> str:
    """Register a task (built-in name or TOML path) as ``safectrl/<Name>-v0``; returns the id.

    Registering a second task file under an id already taken raises :class:`TaskError`.
    """
    spec = _tasks.load(name_or_path)
    env_id = spec.env_id
    existing = gymnasium.registry.get(env_id)
    if existing is None:
        gymnasium.register(id=env_id, entry_point="safectrl.envs.env:SafeCtrlEnv", kwargs={"task": str(name_or_path)},
                           order_enforce=False)  # the env refuses a step before reset itself, with an ActionError
    elif _tasks.resolve(existing.kwargs["task"]).resolve() != _tasks.resolve(name_or_path).resolve():
        raise TaskError(f"{env_id} is already registered for {existing.kwargs['task']!r}; give the task in "
                        f"{name_or_path!r} another 'name'")
    return env_id


def make(task: str | TaskSpec, **kwargs: Any) -> SafeCtrlEnv:
    """Build an environment directly (no gymnasium wrappers): the fastest route for inner loops."""
    return SafeCtrlEnv(task, **kwargs)


__all__ = ["SafeCtrlEnv", "SafetyGymnasiumAdapter", "make", "observation_dim", "observation_layout", "register_task"]
