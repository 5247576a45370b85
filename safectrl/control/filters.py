"""Safety filters on one protocol: the SER tangent-space projection and a discrete-time CBF.

Every filter takes the observation (the tool-tip position is ``obs[:dim]``) and a nominal
action in ``[-1, 1]^dim`` and returns a :class:`FilterResult`. Both filters here solve

    min ||a - a_g||^2   s.t.   n^T a  (= or <=)  b,   -1 <= a <= 1

for one linear constraint built from a *risk function* at the current position:

- :class:`SERProjection` (the paper, section IV-B): while ``G(p) <= xi`` the action passes
  unchanged; otherwise ``n = grad G(p)`` and, in mode ``"tangent"``, ``n^T a = 0`` (the paper's
  equations (6) to (8): motion along the tangent space of the level set), or in mode
  ``"halfspace"``, ``max_step * n^T a <= -k (G(p) - xi)`` (a step that recovers toward safety).
- :class:`CBFFilter`: ``h(p_next) >= (1 - alpha) h(p)`` linearised, with ``h`` the analytic
  signed distance or ``xi - G(p)`` from the critic.

With the box inactive the problem has a closed form (one projection); it is used whenever its
answer lies in the box, and otherwise the QP is solved with qpsolvers (``solver=``). A solver
failure or an infeasible problem never passes the unsafe action: it takes the configured
``fallback`` (``"brake"``: zero velocity; ``"raise"``: :class:`~safectrl.errors.SolverError`),
and the result says so.

A risk function is anything with ``value_and_grad(p) -> (float, ndarray)``.
:class:`CasadiRisk` evaluates a ``casadi.Function`` (the compiled critic, or the analytic oracle of
:func:`oracle_risk`) through CasADi's zero-copy buffer interface, about 0.4 us a call.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np

from safectrl.errors import ConfigError, SolverError

FALLBACKS = ("brake", "raise")
# The iterative back ends stop at about 1e-3 (OSQP) or 1e-5 (ProxQP) by default: a safety
# projection must be exact, so they are asked for much tighter tolerances.
QP_OPTIONS: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "verbose": False},
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0},
}
MODES = ("tangent", "halfspace")


@dataclass(slots=True)
class FilterResult:
    """What a filter did with one action (slotted, not frozen: it is made every control step)."""

    action: np.ndarray
    """The action to execute (the nominal one when the filter did not intervene)."""
    intervened: bool
    """Whether the action was changed."""
    value: float
    """The risk (or barrier) value at the state: ``G(p)`` for SER, ``h(p)`` for the CBF."""
    status: str
    """``"pass"``, ``"closed_form"``, ``"qp"``, or ``"fallback: <reason>"``."""
    solve_time: float
    """Seconds for the whole filter call (risk value and gradient plus projection)."""
    fallback: str | None = None
    """The fallback taken (``"brake"``), if the projection failed."""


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


def installed_qp_solvers() -> list[str]:
    import qpsolvers

    return sorted(qpsolvers.available_solvers)


def _check_solver(solver: str) -> None:
    if solver == "closed_form":
        return
    available = installed_qp_solvers()
    if solver not in available:
        raise SolverError(f"QP solver {solver!r} is not installed; installed: {', '.join(available) or 'none'}. "
                          f"Install it with: pip install qpsolvers {solver}  (e.g. pip install daqp)")


class Projection:
    """``min ||a - a_g||^2  s.t.  n^T a (= | <=) b,  lo <= a <= hi``: closed form, then QP.

    ``solver`` names a qpsolvers back end used when the closed form leaves the box (or
    ``"closed_form"`` to never call one: then a box violation takes the fallback).
    """

    def __init__(self, dim: int, solver: str = "daqp", fallback: str = "brake",
                 lo: float | np.ndarray = -1.0, hi: float | np.ndarray = 1.0) -> None:
        if fallback not in FALLBACKS:
            raise ConfigError(f"fallback {fallback!r} is not one of {FALLBACKS}")
        _check_solver(solver)
        self.dim, self.solver, self.fallback = dim, solver, fallback
        self.lo = np.broadcast_to(np.asarray(lo, dtype=float), (dim,)).copy()
        self.hi = np.broadcast_to(np.asarray(hi, dtype=float), (dim,)).copy()
        if np.any(self.lo > 0) or np.any(self.hi < 0):
            raise ConfigError("the action box must contain zero (lo <= 0 <= hi), so that braking is always feasible")
        self._eye = np.eye(dim)
        self.qp_calls = 0
        self.failures = 0

    def solve(self, a_g: np.ndarray, n: np.ndarray, b: float, equality: bool) -> tuple[np.ndarray, str, str | None]:
        """Return ``(action, status, fallback)``; an unchanged action is ``a_g`` itself."""
        nn = float(n @ n)
        if not math.isfinite(nn) or not math.isfinite(b):
            return self._fail(f"non-finite constraint (|n|^2={nn}, b={b})")
        if nn < 1e-18:  # no gradient: the constraint says nothing about the action
            if equality or b >= 0.0:
                return a_g, "closed_form", None  # unchanged: the very same array
            return self._fail("zero gradient with a recovery demand: infeasible")
        excess = float(n @ a_g) - b
        if not equality and excess <= 0.0:
            return a_g, "closed_form", None
        a = a_g - (excess / nn) * n
        if np.all(a >= self.lo - 1e-12) and np.all(a <= self.hi + 1e-12):
            return np.minimum(np.maximum(a, self.lo), self.hi), "closed_form", None
        if self.solver == "closed_form":
            return self._fail("the closed form leaves the action box and no QP solver is configured")
        return self._qp(a_g, n, b, equality)

    def _qp(self, a_g: np.ndarray, n: np.ndarray, b: float, equality: bool) -> tuple[np.ndarray, str, str | None]:
        import qpsolvers

        self.qp_calls += 1
        row, rhs = n.reshape(1, -1), np.array([b])
        eye = self._eye
        if self.solver == "osqp":  # OSQP takes sparse matrices (qpsolvers converts, and warns, otherwise)
            import scipy.sparse as sp

            eye, row = sp.csc_matrix(eye), sp.csc_matrix(row)
        problem = qpsolvers.Problem(eye, -a_g, None if equality else row, None if equality else rhs,
                                    row if equality else None, rhs if equality else None, self.lo, self.hi)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PendingDeprecationWarning)  # osqp's raise_error notice
                solution = qpsolvers.solve_problem(problem, solver=self.solver, **QP_OPTIONS.get(self.solver, {}))
        except Exception as exc:  # a back end's own error is a solver failure, never a pass
            return self._fail(f"{self.solver} raised {type(exc).__name__}: {exc}")
        x = solution.x
        if not solution.found or x is None or not np.all(np.isfinite(x)):
            return self._fail(f"{self.solver} found no solution (infeasible or failed)")
        viol = float(n @ x) - b
        if (abs(viol) if equality else viol) > 1e-6 * max(1.0, math.sqrt(float(n @ n))):
            return self._fail(f"{self.solver} returned a point violating the constraint by {viol:.2e}")
        return np.minimum(np.maximum(x, self.lo), self.hi), "qp", None

    def _fail(self, reason: str) -> tuple[np.ndarray, str, str | None]:
        self.failures += 1
        if self.fallback == "raise":
            raise SolverError(f"safety projection failed: {reason}")
        return np.zeros(self.dim), f"fallback: {reason}", "brake"


class _LinearConstraintFilter:
    """Shared loop of the filters: read the position, evaluate, project, time it, count."""

    def __init__(self, dim: int, solver: str, fallback: str) -> None:
        self.dim = dim
        self.projection = Projection(dim, solver=solver, fallback=fallback)
        self.calls = 0
        self.interventions = 0
        self.fallbacks = 0

    def reset(self) -> None:
        """Per-episode state: none (counters accumulate over the filter's life)."""

    def _finish(self, t0: float, a_g: np.ndarray, value: float, out: tuple[np.ndarray, str, str | None] | None) -> FilterResult:
        self.calls += 1
        if out is None:
            return FilterResult(a_g, False, value, "pass", time.perf_counter() - t0)
        action, status, fallback = out
        changed = action is not a_g
        self.interventions += int(changed)
        self.fallbacks += int(fallback is not None)
        return FilterResult(action, changed, value, status, time.perf_counter() - t0, fallback)

    @staticmethod
    def _nominal(action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        return np.minimum(np.maximum(a, -1.0), 1.0)


class SERProjection(_LinearConstraintFilter):
    """Safe Experience Reshaping: project risky actions onto the tangent space of ``{G = G(p)}``.

    Args:
        risk: the critic (``value_and_grad``), e.g. ``CasadiRisk(to_casadi(critic))``, or
            :func:`oracle_risk` for the analytic oracle.
        xi: the safety threshold: the action passes unchanged while ``G(p) <= xi``.
        mode: ``"tangent"`` (``grad G^T a = 0``, the paper) or ``"halfspace"``
            (``max_step * grad G^T a <= -k (G - xi)``: moves back toward ``G = xi``).
        k: recovery rate of the halfspace mode (fraction of the excess removed per step).
        max_step: the task's ``dynamics.max_step`` (task units per step at full action).
        solver: qpsolvers back end for when the box binds (default ``daqp``: exact and the
            fastest measured here; see ``safectrl bench filter``), or ``"closed_form"``.
        fallback: ``"brake"`` (zero action) or ``"raise"`` on an infeasible or failed QP.
    """

    def __init__(self, risk: RiskFunction, xi: float, *, dim: int, mode: str = "tangent", k: float = 0.5,
                 max_step: float = 0.02, solver: str = "daqp", fallback: str = "brake") -> None:
        if mode not in MODES:
            raise ConfigError(f"mode {mode!r} is not one of {MODES}")
        if not (math.isfinite(xi) and math.isfinite(k) and k > 0 and max_step > 0):
            raise ConfigError(f"need finite xi, k > 0 and max_step > 0; got xi={xi}, k={k}, max_step={max_step}")
        super().__init__(dim, solver, fallback)
        self.risk, self.xi, self.mode, self.k, self.max_step = risk, float(xi), mode, float(k), float(max_step)

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        a_g = self._nominal(action)
        value, grad = self.risk.value_and_grad(obs[: self.dim])
        if value <= self.xi:
            return self._finish(t0, a_g, value, None)
        if self.mode == "tangent":
            out = self.projection.solve(a_g, grad, 0.0, equality=True)
        else:
            out = self.projection.solve(a_g, grad, -self.k * (value - self.xi) / self.max_step, equality=False)
        return self._finish(t0, a_g, value, out)


class CBFFilter(_LinearConstraintFilter):
    """Discrete-time control barrier function filter, linearised at each step.

    Keeps ``h(p_next) >= (1 - alpha) h(p)`` with ``p_next = p + max_step * a``, to first order:
    ``-grad h^T a <= alpha h(p) / max_step``. For a convex constraint region the signed
    distance is convex outside it, so the linearisation under-estimates ``h(p_next)`` and the
    true condition holds too. ``barrier`` is :func:`barrier_function` (analytic) or
    :class:`CriticBarrier` (``xi - G``). ``margin`` shifts the barrier: ``h - margin``.
    """

    def __init__(self, barrier: RiskFunction, *, dim: int, alpha: float = 0.2, max_step: float = 0.02,
                 margin: float = 0.0, solver: str = "daqp", fallback: str = "brake") -> None:
        if not (0.0 < alpha <= 1.0 and max_step > 0 and math.isfinite(margin)):
            raise ConfigError(f"need 0 < alpha <= 1, max_step > 0, finite margin; got {alpha}, {max_step}, {margin}")
        super().__init__(dim, solver, fallback)
        self.barrier, self.alpha, self.max_step, self.margin = barrier, float(alpha), float(max_step), float(margin)

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        a_g = self._nominal(action)
        h, grad = self.barrier.value_and_grad(obs[: self.dim])
        h -= self.margin
        out = self.projection.solve(a_g, -grad, self.alpha * h / self.max_step, equality=False)
        if out[0] is a_g:
            out = None  # the nominal action already satisfies the barrier condition
        return self._finish(t0, a_g, h, out)


class JointSpaceSERProjection:
    """The SER projection imposed on joint velocities: ``grad G(p)^T (J(q) / scale) qdot = 0``.

    For a robot embodiment (the PSM): ``p`` is the tool tip in task units, ``J`` the Pinocchio
    tip Jacobian (robot frame, metres), ``scale`` metres per task unit, and the box is the
    joint velocity limits. The projected joint velocity moves the tip along the tangent space
    of the learned constraint, like the task-space projection, whatever the arm's redundancy.

    Args:
        risk, xi, mode, k, solver, fallback: as :class:`SERProjection`.
        manipulator: a :class:`~safectrl.kinematics.Manipulator`.
        frame: the task frame of the environment (``env.frame``).
        dt: the control period (for the halfspace mode's rate).
    """

    def __init__(self, risk: RiskFunction, xi: float, *, manipulator: Any, frame: Any, dt: float,
                 mode: str = "tangent", k: float = 0.5, solver: str = "daqp", fallback: str = "brake") -> None:
        if mode not in MODES:
            raise ConfigError(f"mode {mode!r} is not one of {MODES}")
        self.risk, self.xi, self.mode, self.k, self.dt = risk, float(xi), mode, float(k), float(dt)
        self.kin, self.frame = manipulator, frame
        v = np.asarray(manipulator.velocity_limits, dtype=float)
        self.projection = Projection(manipulator.n, solver=solver, fallback=fallback, lo=-v, hi=v)

    def filter_joint_velocity(self, q: np.ndarray, qdot: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        qdot = np.asarray(qdot, dtype=float)
        tip, jac = self.kin.tip_kinematics(q)
        dim = self.frame.dim
        p = self.frame.to_task(tip)
        value, grad = self.risk.value_and_grad(p)
        if value <= self.xi:
            return FilterResult(qdot, False, value, "pass", time.perf_counter() - t0)
        n_q = jac[:dim].T @ grad / self.frame.scale  # dG/dq
        if self.mode == "tangent":
            action, status, fallback = self.projection.solve(qdot, n_q, 0.0, equality=True)
        else:
            action, status, fallback = self.projection.solve(qdot, n_q, -self.k * (value - self.xi) / self.dt, equality=False)
        changed = action is not qdot
        return FilterResult(action, changed, value, status, time.perf_counter() - t0, fallback)
