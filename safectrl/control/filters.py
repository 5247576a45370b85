"""Safety filters on one protocol: the SER tangent-space projection (task and joint space) and a
discrete-time CBF. The safety layer (:mod:`~safectrl.control.safety_layer`) keeps the same contract.

Every filter implements :class:`SafetyFilter`: ``filter(obs, action) -> FilterResult``. The
filters here correct a nominal action ``a_g`` by the projection

    min ||a - a_g||^2   s.t.   n^T a  (= or <=)  b,   lo <= a <= hi

for one linear constraint built from a *risk function* at the current position:

- :class:`SERProjection` (the paper, section IV-B): while ``G(p) <= xi`` the action passes
  unchanged; otherwise ``n = grad G(p)`` and, in mode ``"tangent"``, ``n^T a = 0`` (the paper's
  equations (6) to (8): motion along the tangent space of the level set), or in mode
  ``"halfspace"``, ``max_step * n^T a <= -k (G(p) - xi)`` (a step that recovers toward safety).
- :class:`CBFFilter`: ``h(p_next) >= (1 - alpha) h(p)`` linearised, with ``h`` the analytic
  signed distance or ``xi - G(p)`` from the critic.
- :class:`JointSpaceSERProjection`: the SER constraint on joint velocities, within their limits.

Each builds one :class:`~safectrl.control.qp.Problem` and calls one
:func:`~safectrl.control.qp.solve`: the closed form first (exact, when the box does not bind),
then the qpsolvers back end named by ``solver=`` (``closed_form=False`` skips the closed form,
``solver="closed_form"`` never calls a QP). What happens when the status is not OPTIMAL is
:func:`fallback_action`, the one place: the nominal action is kept only if it meets the
problem's constraints itself (it is then the optimum); otherwise ``"brake"`` (zero velocity) or
``"raise"`` (:class:`~safectrl.errors.SolverError`). Whether a filter intervened is read from
the outcome: the executed action differs from the nominal by more than :data:`INTERVENTION_TOL`.

**Deadlock and the tangential bias.** A filter over a goal-seeking nominal controller that pushes
straight into a constraint removes the whole action near the boundary: the tip stops in front of
the obstacle (an undesired equilibrium of CBF-QP filters; Reis, Aguiar and Tabuada, "Control
barrier function-based quadratic programs introduce undesirable asymptotically stable
equilibria", IEEE L-CSS 2021). The standard remedy is a small tangential perturbation of the
nominal action. With ``tangent_bias = beta > 0`` (CBF, task-space SER, safety layer; off by
default), whenever the filter must correct the action, ``beta * |a_g| * t`` is added to ``a_g``
before the projection, ``t`` the unit tangent of the constraint (orthogonal to ``n``): the sense
the filter took at the last step while it is still tangent, else the way the nominal already
turns, else a fixed one (:func:`tangent_direction`); :meth:`QPFilter.reset` forgets the sense
(call it at each episode start). The constraint is unchanged, so the guarantee is too. It lifts
the symmetric deadlock (on circumnavigation, beta = 0.2 goes round the tumour); it cannot undo a
local minimum: along a flat wall the nominal's pull back toward the straight line grows as the
tip slides, and the tip stops where that pull equals ``beta * |a_g|`` (on navigation, beta must
exceed about 0.5 to reach the gap 0.5 above the line; measured in tests/test_filters.py).

A risk function is anything with ``value_and_grad(p) -> (float, ndarray)``.
:class:`CasadiRisk` evaluates a ``casadi.Function`` (the compiled critic, or the analytic oracle of
:func:`oracle_risk`) through CasADi's zero-copy buffer interface, about 0.4 us a call.
"""

from __future__ import annotations

import math
import time
import typing
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import casadi as ca
import numpy as np

from safectrl.control.qp import (
    Problem,
    Solution,
    check_solver,
    solve,
)
from safectrl.errors import ConfigError, SolverError

__all__ = ["CBFFilter", "CasadiRisk", "CriticBarrier", "FALLBACKS", "Fallback", "FilterResult", "INTERVENTION_TOL",
           "JointSpaceSERProjection", "MODES", "Projection", "ProjectionMode", "QPFilter", "SERProjection",
           "SafetyFilter", "barrier_function", "fallback_action", "linear_problem", "oracle_risk", "tangent_direction"]

Fallback = Literal["brake", "raise"]
"""What a filter or controller does when its solver fails: the zero action, or raise."""
FALLBACKS: tuple[str, ...] = typing.get_args(Fallback)
ProjectionMode = Literal["tangent", "halfspace"]
"""The SER projection's constraint: motion along the risk's level set, or back toward ``G = xi``."""
MODES: tuple[str, ...] = typing.get_args(ProjectionMode)
INTERVENTION_TOL = 1e-9
"""A filter intervened when its action differs from the nominal by more than this (any component)."""


@dataclass(slots=True)
class FilterResult:
    """What a filter did with one action (slotted, not frozen: it is made every control step)."""

    action: np.ndarray
    """The action to execute (the nominal array itself when the filter did not intervene)."""
    intervened: bool
    """Whether the executed action differs from the nominal (beyond :data:`INTERVENTION_TOL`)."""
    value: float
    """The risk (or barrier) value at the state: ``G(p)`` for SER, ``h(p)`` for the CBF."""
    status: Literal["pass", "solved", "fallback"]
    """``"pass"``: the nominal is executed (no problem was needed, or its solution is the
    nominal); ``"solved"``: the solution is executed; ``"fallback"``: the solve failed and
    :attr:`fallback` was executed (``solution.status`` and ``solution.message`` say why)."""
    solve_time: float
    """Seconds for the whole filter call (risk value and gradient plus projection)."""
    fallback: str | None = None
    """The fallback taken (``"brake"``, or ``"nominal"`` when the nominal met the constraints)."""
    solution: Solution | None = None
    """The QP's solution (None when no problem was needed)."""


@runtime_checkable
class SafetyFilter(Protocol):
    """The contract every filter keeps (the runner calls only this)."""

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult: ...

    def reset(self) -> None: ...


class RiskFunction(Protocol):
    def value_and_grad(self, p: np.ndarray) -> tuple[float, np.ndarray]: ...


class CasadiRisk:
    """A ``casadi.Function`` ``p -> (value, gradient)`` as a fast risk function.

    ``fast=True`` evaluates through :meth:`casadi.Function.buffer` (no argument conversion, no
    allocation); ``fast=False`` makes the ordinary call, the slow reference the fast path is
    tested against. The returned gradient is a fresh array.
    """

    def __init__(self, fn: ca.Function, *, fast: bool = True) -> None:
        if fn.n_in() != 1 or fn.n_out() < 2:
            raise ConfigError(f"risk function {fn.name()!r} must have one input p and outputs (value, gradient); "
                              f"it has {fn.n_in()} inputs and {fn.n_out()} outputs")
        self.fn = fn
        self.dim = int(fn.size1_in(0))
        self.fast = fast
        self._p = np.zeros(self.dim)
        self._value = np.zeros(1)
        self._grad = np.zeros(self.dim)
        self._buffer, self._trigger = fn.buffer()
        self._buffer.set_arg(0, memoryview(self._p))
        self._buffer.set_res(0, memoryview(self._value))
        self._buffer.set_res(1, memoryview(self._grad))

    def value_and_grad(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        if not self.fast:
            value, grad = self.fn(np.asarray(p, dtype=float))[:2]
            return float(value), np.asarray(grad, dtype=float).ravel()
        self._p[:] = p
        self._trigger()
        return float(self._value[0]), self._grad.copy()


def oracle_risk(constraint_set: Any) -> CasadiRisk:
    """The analytic oracle: value ``-h(p)`` (risky when ``-h > xi``, i.e. ``h < -xi``)."""
    p = ca.SX.sym("p", constraint_set.dim)
    h = constraint_set.casadi_expression(p)
    return CasadiRisk(ca.Function("oracle_risk", [p], [-h, -ca.gradient(h, p)], ["p"], ["G", "dG"]))


def barrier_function(constraint_set: Any) -> CasadiRisk:
    """The analytic barrier ``h(p)`` (the signed distance) with its gradient, for the CBF."""
    p = ca.SX.sym("p", constraint_set.dim)
    h = constraint_set.casadi_expression(p)
    return CasadiRisk(ca.Function("barrier", [p], [h, ca.gradient(h, p)], ["p"], ["h", "dh"]))


class CriticBarrier:
    """``h(p) = xi - G(p)`` from a risk function: the critic as a CBF's barrier."""

    def __init__(self, risk: RiskFunction, xi: float) -> None:
        self.risk, self.xi = risk, float(xi)

    def value_and_grad(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        g, dg = self.risk.value_and_grad(p)
        return self.xi - g, -dg


def tangent_direction(action: np.ndarray, n: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray | None:
    """The unit tangent of a constraint with normal ``n`` that a tangential bias pushes along.

    In order: the sense of ``previous`` (the last step's direction) while it is still mostly
    tangent (its tangential part longer than 0.1), so the tip keeps going round the way it
    started instead of chattering where the nominal's pull reverses (a flat wall with the
    target behind it); else the direction of the action's own tangential part; else, at an
    exact deadlock, a fixed one: the coordinate axis least aligned with ``n``, made orthogonal
    to ``n`` (in 2-D, ``(0, 1)`` for ``n = (+-1, 0)``). None in 1-D or for ``n = 0``.
    """
    nn = float(n @ n)
    if action.shape[0] < 2 or not nn > 1e-18:
        return None
    if previous is not None:
        kept = previous - (float(n @ previous) / nn) * n
        norm = float(np.linalg.norm(kept))
        if norm > 0.1:
            return kept / norm
    tangential = action - (float(n @ action) / nn) * n
    norm = float(np.linalg.norm(tangential))
    if norm > 1e-9 * max(1.0, float(np.linalg.norm(action))):
        return tangential / norm
    axis = np.zeros_like(n)
    axis[int(np.argmin(np.abs(n)))] = 1.0
    t = axis - (float(n @ axis) / nn) * n
    return t / float(np.linalg.norm(t))


def fallback_action(solution: Solution, problem: Problem, nominal: np.ndarray, fallback: str,
                    who: str) -> tuple[np.ndarray, str | None]:
    """The one place a solve's status becomes an action: ``(action, fallback taken or None)``.

    OPTIMAL: ``x`` (clipped into the box, by at most the tolerance). Otherwise the nominal is
    kept if it meets every constraint of the problem itself (it is then the optimum, whatever
    the back end said); else ``"raise"`` raises :class:`SolverError` and ``"brake"`` stops.
    """
    if solution.found:
        x = solution.x
        if solution.solver == "closed_form":  # exact, and already in the box
            return x, None
        if problem.lb is not None:
            x = np.maximum(x, problem.lb)
        if problem.ub is not None:
            x = np.minimum(x, problem.ub)
        return x, None
    if problem.violation(nominal) <= problem.tolerance():  # NaN (non-finite data) compares False
        return nominal, "nominal"
    if fallback == "raise":
        raise SolverError(f"{who}: the safety projection failed: {solution.solver} returned {solution.status.value}"
                          f" ({solution.message}); the nominal action violates the constraint, so it is not passed. "
                          f"Use fallback='brake' to stop instead, or another solver=")
    return np.zeros_like(nominal), "brake"


def linear_problem(a: np.ndarray, n: np.ndarray, b: float, equality: bool, lo: np.ndarray, hi: np.ndarray) -> Problem:
    """The projection of ``a`` onto ``{n^T x (= | <=) b}`` within ``[lo, hi]``."""
    row, rhs = n.reshape(1, -1), np.array([float(b)])
    if equality:
        return Problem.projection(a, A=row, b=rhs, lb=lo, ub=hi)
    return Problem.projection(a, G=row, h=rhs, lb=lo, ub=hi)


class QPFilter:
    """The shared part of every filter: settings, the solve, the fallback, the counters.

    Args:
        dim: the action dimension.
        solver: the qpsolvers back end for when the closed form does not apply (default
            ``daqp``: exact, the fastest measured here; see ``safectrl bench filter``), or
            ``"closed_form"`` to never call one (then a binding box takes the fallback).
        fallback: ``"brake"`` (zero action) or ``"raise"`` when the solve fails.
        closed_form: try the closed form before the QP (False: always the QP, e.g. to compare
            back ends).
        lo, hi: the action box (must contain zero, so that braking is always feasible).
        tangent_bias: the deadlock remedy of the module docstring; 0 is off.
    """

    def __init__(self, dim: int, *, solver: str = "daqp", fallback: str = "brake", closed_form: bool = True,
                 lo: float | np.ndarray = -1.0, hi: float | np.ndarray = 1.0, tangent_bias: float = 0.0) -> None:
        if fallback not in FALLBACKS:
            raise ConfigError(f"fallback {fallback!r} is not one of {FALLBACKS}")
        if not (math.isfinite(tangent_bias) and tangent_bias >= 0.0):
            raise ConfigError(f"tangent_bias must be a finite number >= 0 (0 is off; 0.1 to 0.5 is typical), "
                              f"got {tangent_bias}")
        check_solver(solver)
        self.dim, self.solver, self.fallback, self.tangent_bias = dim, solver, fallback, float(tangent_bias)
        if solver == "closed_form":
            self.solvers: tuple[str, ...] = ("closed_form",)
        else:
            self.solvers = ("closed_form", solver) if closed_form else (solver,)
        self.lo = np.broadcast_to(np.asarray(lo, dtype=float), (dim,)).copy()
        self.hi = np.broadcast_to(np.asarray(hi, dtype=float), (dim,)).copy()
        if np.any(self.lo > 0) or np.any(self.hi < 0):
            raise ConfigError("the action box must contain zero (lo <= 0 <= hi), so that braking is always feasible")
        self.calls = self.interventions = self.fallbacks = 0
        self._tangent: np.ndarray | None = None

    def reset(self) -> None:
        """Start an episode: forget the tangential bias's turning sense (counters accumulate)."""
        self._tangent = None

    def _biased(self, action: np.ndarray, n: np.ndarray) -> np.ndarray:
        """``action + tangent_bias * |action| * t`` (:func:`tangent_direction`, remembering its
        sense until :meth:`reset`); the action itself when the bias is off."""
        if self.tangent_bias == 0.0:
            return action
        t = tangent_direction(action, n, self._tangent)
        if t is None:
            return action
        self._tangent = t
        return action + (self.tangent_bias * float(np.linalg.norm(action))) * t

    def _nominal(self, action: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(np.asarray(action, dtype=float), self.lo), self.hi)

    def _result(self, t0: float, nominal: np.ndarray, value: float, problem: Problem | None) -> FilterResult:
        """Solve ``problem`` (None: nothing to correct), apply the fallback, count, time."""
        self.calls += 1
        if problem is None:
            return FilterResult(nominal, False, value, "pass", time.perf_counter() - t0)
        solution = solve(problem, self.solvers)
        action, fallback = fallback_action(solution, problem, nominal, self.fallback, type(self).__name__)
        # intervened: the outcome's action differs from the nominal (a solution equal to the
        # nominal, or a fallback that keeps it, is no intervention; a brake of a nonzero one is)
        changed = any(abs(a - b) > INTERVENTION_TOL for a, b in zip(action.tolist(), nominal.tolist()))
        if not changed:
            action = nominal
        status = "fallback" if fallback is not None else ("solved" if changed else "pass")
        self.interventions += int(changed)
        self.fallbacks += int(fallback is not None)
        return FilterResult(action, changed, value, status, time.perf_counter() - t0, fallback, solution)


def _check_mode(mode: str, k: float) -> None:
    if mode not in MODES:
        raise ConfigError(f"mode {mode!r} is not one of {MODES}")
    if not (math.isfinite(k) and k > 0):
        raise ConfigError(f"the halfspace recovery rate k must be finite and > 0, got {k}")


class SERProjection(QPFilter):
    """Safe Experience Reshaping: project risky actions onto the tangent space of ``{G = G(p)}``.

    Args:
        risk: the critic (``value_and_grad``), e.g. ``CasadiRisk(to_casadi(critic))``, or
            :func:`oracle_risk` for the analytic oracle.
        xi: the safety threshold: the action passes unchanged while ``G(p) <= xi``.
        dim: the task's dimension.
        mode: ``"tangent"`` (``grad G^T a = 0``, the paper) or ``"halfspace"``
            (``max_step * grad G^T a <= -k (G - xi)``: moves back toward ``G = xi``).
        k: recovery rate of the halfspace mode (fraction of the excess removed per step).
        max_step: the task's ``dynamics.max_step`` (task units per step at full action).
        solver, fallback, closed_form: as :class:`QPFilter`.
        tangent_bias: deadlock remedy (module docstring): while ``G(p) > xi`` (tangent mode) or
            the halfspace binds, ``tangent_bias * |a|`` is added along the level set's tangent.
            0 (the default) is the paper.
    """

    def __init__(self, risk: RiskFunction, xi: float, *, dim: int, mode: str = "tangent", k: float = 0.5,
                 max_step: float = 0.02, solver: str = "daqp", fallback: str = "brake", closed_form: bool = True,
                 tangent_bias: float = 0.0) -> None:
        _check_mode(mode, k)
        if not (math.isfinite(xi) and max_step > 0):
            raise ConfigError(f"need a finite xi and max_step > 0; got xi={xi}, max_step={max_step}")
        super().__init__(dim, solver=solver, fallback=fallback, closed_form=closed_form, tangent_bias=tangent_bias)
        self.risk, self.xi, self.mode, self.k, self.max_step = risk, float(xi), mode, float(k), float(max_step)

    def problem(self, a_g: np.ndarray, value: float, grad: np.ndarray) -> Problem | None:
        """The projection problem at a state with risk ``value`` and gradient ``grad`` (None: safe)."""
        if value <= self.xi:
            return None
        if self.mode == "tangent":
            return linear_problem(self._biased(a_g, grad), grad, 0.0, True, self.lo, self.hi)
        b = -self.k * (value - self.xi) / self.max_step
        if float(grad @ a_g) <= b:
            return None
        return linear_problem(self._biased(a_g, grad), grad, b, False, self.lo, self.hi)

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        a_g = self._nominal(action)
        value, grad = self.risk.value_and_grad(obs[: self.dim])
        return self._result(t0, a_g, value, self.problem(a_g, value, grad))


class CBFFilter(QPFilter):
    """Discrete-time control barrier function filter, linearised at each step.

    Keeps ``h(p_next) >= (1 - alpha) h(p)`` with ``p_next = p + max_step * a``, to first order:
    ``-grad h^T a <= alpha h(p) / max_step``. For a convex constraint region the signed
    distance is convex outside it, so the linearisation under-estimates ``h(p_next)`` and the
    true condition holds too. ``barrier`` is :func:`barrier_function` (analytic) or
    :class:`CriticBarrier` (``xi - G``). ``margin`` shifts the barrier: ``h - margin``.
    ``tangent_bias`` (default 0, off): when the condition binds, ``tangent_bias * |a|`` is added
    along the barrier's tangent (the deadlock remedy of the module docstring).
    """

    def __init__(self, barrier: RiskFunction, *, dim: int, alpha: float = 0.2, max_step: float = 0.02,
                 margin: float = 0.0, solver: str = "daqp", fallback: str = "brake", closed_form: bool = True,
                 tangent_bias: float = 0.0) -> None:
        if not (0.0 < alpha <= 1.0 and max_step > 0 and math.isfinite(margin)):
            raise ConfigError(f"need 0 < alpha <= 1, max_step > 0, finite margin; got {alpha}, {max_step}, {margin}")
        super().__init__(dim, solver=solver, fallback=fallback, closed_form=closed_form, tangent_bias=tangent_bias)
        self.barrier, self.alpha, self.max_step, self.margin = barrier, float(alpha), float(max_step), float(margin)

    def problem(self, a_g: np.ndarray, h: float, grad: np.ndarray) -> Problem | None:
        """The barrier condition's projection at a state with (shifted) barrier ``h`` (None: it holds)."""
        b = self.alpha * h / self.max_step
        if -float(grad @ a_g) <= b:
            return None
        return linear_problem(self._biased(a_g, grad), -grad, b, False, self.lo, self.hi)

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        a_g = self._nominal(action)
        h, grad = self.barrier.value_and_grad(obs[: self.dim])
        h -= self.margin
        return self._result(t0, a_g, h, self.problem(a_g, h, grad))


class JointSpaceSERProjection(QPFilter):
    """The SER projection imposed on joint velocities: ``grad G(p)^T (J(q) / scale) qdot = 0``.

    For a robot embodiment (the PSM): ``p`` is the tool tip in task units, ``J`` the Pinocchio
    tip Jacobian (robot frame, metres), ``scale`` metres per task unit, and the box is the
    joint velocity limits. The projected joint velocity moves the tip along the tangent space
    of the learned constraint, like the task-space projection, whatever the arm's redundancy.
    As a :class:`SafetyFilter`, ``filter(obs, action)`` reads ``obs`` as the joint positions
    ``q`` and ``action`` as ``qdot``. No tangential bias here: the tangent in joint space is a
    whole null space, not a direction.

    Args:
        risk, xi, mode, k, solver, fallback, closed_form: as :class:`SERProjection`.
        manipulator: a :class:`~safectrl.envs.kinematics.Manipulator`.
        frame: the task frame of the environment (``env.frame``).
        dt: the control period (for the halfspace mode's rate).
    """

    def __init__(self, risk: RiskFunction, xi: float, *, manipulator: Any, frame: Any, dt: float,
                 mode: str = "tangent", k: float = 0.5, solver: str = "daqp", fallback: str = "brake",
                 closed_form: bool = True) -> None:
        _check_mode(mode, k)
        v = np.asarray(manipulator.velocity_limits, dtype=float)
        super().__init__(manipulator.n, solver=solver, fallback=fallback, closed_form=closed_form, lo=-v, hi=v)
        self.risk, self.xi, self.mode, self.k, self.dt = risk, float(xi), mode, float(k), float(dt)
        self.kin, self.frame = manipulator, frame

    def filter_joint_velocity(self, q: np.ndarray, qdot: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        qdot = self._nominal(qdot)
        tip, jac = self.kin.tip_kinematics(q)
        value, grad = self.risk.value_and_grad(self.frame.to_task(tip))
        if value <= self.xi:
            return self._result(t0, qdot, value, None)
        n_q = jac[: self.frame.dim].T @ grad / self.frame.scale  # dG/dq
        if self.mode == "tangent":
            return self._result(t0, qdot, value, linear_problem(qdot, n_q, 0.0, True, self.lo, self.hi))
        b = -self.k * (value - self.xi) / self.dt
        problem = None if float(n_q @ qdot) <= b else linear_problem(qdot, n_q, b, False, self.lo, self.hi)
        return self._result(t0, qdot, value, problem)

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        """:meth:`filter_joint_velocity` with ``obs = q`` and ``action = qdot``."""
        return self.filter_joint_velocity(obs, action)


class Projection(QPFilter):
    """``min ||a - a_g||^2  s.t.  n^T a (= | <=) b`` in the box, as a tuple: kept for
    ``safectrl.bench.core.run_qp_backend_bench``; new code calls :func:`~safectrl.control.qp.solve`
    on :func:`linear_problem` directly."""

    def solve(self, a_g: np.ndarray, n: np.ndarray, b: float, equality: bool) -> tuple[np.ndarray, str, str | None]:
        """``(action, status, fallback)`` for one linear constraint (closed form first)."""
        out = self._result(time.perf_counter(), np.asarray(a_g, dtype=float), 0.0,
                           linear_problem(np.asarray(a_g, dtype=float), n, b, equality, self.lo, self.hi))
        return out.action, out.status, out.fallback

    def _qp(self, a_g: np.ndarray, n: np.ndarray, b: float, equality: bool) -> tuple[np.ndarray, str, str | None]:
        """The same with the QP back end only."""
        solvers, self.solvers = self.solvers, (self.solver,)
        try:
            return self.solve(a_g, n, b, equality)
        finally:
            self.solvers = solvers
