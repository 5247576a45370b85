"""One front door for the filters' quadratic programs: :class:`Problem` in, :class:`Solution` out.

Every safety filter of :mod:`safectrl.control` (the SER projection in task and joint space, the
CBF filter, the safety layer) builds one :class:`Problem` in qpsolvers' convention,

    min 1/2 x^T P x + q^T x   s.t.   G x <= h,   A x = b,   lb <= x <= ub,

hands it to :func:`solve` with a back end name, and gets one :class:`Solution` back: a
:class:`QPStatus`, ``x``, the constraint violation of ``x`` measured here (never taken on trust
from the back end), the solve time and the back end's name. What a filter does when the status
is not :attr:`QPStatus.OPTIMAL` is decided in one place, :func:`safectrl.control.filters.fallback_action`.

Back ends (:data:`BACKENDS`):

- ``"closed_form"``: for a projection problem (``P = I``, ``q = -nominal``, made by
  :meth:`Problem.projection`): the nominal point itself if it is feasible, else its projection
  onto one constraint row (the only equality row, or one violated inequality row) if that point
  is feasible. Such a point is the optimum (it solves a relaxation and is feasible). Otherwise
  (the box binds, or two rows are active) it answers :attr:`QPStatus.NOT_APPLICABLE` and
  :func:`solve` moves on to the next back end named. Exact, and about ten times faster than a QP.
- ``"daqp"``, ``"quadprog"``, ``"proxqp"``, ``"osqp"``: through qpsolvers, with the tolerances of
  :data:`QP_OPTIONS`. OSQP stops at about 1e-3 by default: it and ProxQP are asked for
  1e-10 (and ProxQP for a closed duality gap). OSQP also prints to the process's stdout from C
  even with ``verbose=False`` (e.g.
  ``ERROR in validate_data``): its calls run with file descriptor 1 redirected, and what it
  printed goes into :attr:`Solution.message`.
"""

from __future__ import annotations

import contextlib
import ctypes
import enum
import functools
import io
import math
import operator
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

from safectrl.errors import SolverError

QP_SOLVERS = ("daqp", "quadprog", "proxqp", "osqp")
"""The qpsolvers back ends the filters know, fastest first as measured here (``safectrl bench filter``)."""
QP_OPTIONS: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "verbose": False, "raise_error": False},
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0, "check_duality_gap": True,
               "eps_duality_gap_abs": 1e-10, "eps_duality_gap_rel": 0.0},
}
"""Options passed to each back end: a safety projection must be exact, not accurate to 1e-3.
Measured on the shared fixture problems (``tests/filter_fixtures.py``), largest deviation from the
brute-force optimum: OSQP at its defaults 2.7e-3, with these 1.6e-10; ProxQP at its defaults
9.6e-2, with ``eps_abs=1e-10`` alone 1.4e-6 (it stops on the residuals with a duality gap
left; hence the gap check); daqp and quadprog are exact (2e-15) with their defaults."""
FEASIBILITY_TOL = 1e-7
"""A returned ``x`` whose constraint violation exceeds this (times ``max(1, largest row norm)``)
is :attr:`QPStatus.INACCURATE`, whatever the back end says."""
_TINY = 1e-18  # a row with a squared norm below this is zero


class QPStatus(enum.Enum):
    """What :func:`solve` found. Only ``OPTIMAL`` may be executed as it is."""

    OPTIMAL = "optimal"
    """``x`` is the optimum, its constraint violation within :data:`FEASIBILITY_TOL`."""
    INFEASIBLE = "infeasible"
    """No point meets the constraints (proved by the closed form, or reported by the back end)."""
    INACCURATE = "inaccurate"
    """The back end returned an ``x`` that violates a constraint beyond the tolerance."""
    FAILED = "failed"
    """The back end raised, returned no solution without saying why, or a non-finite ``x``."""
    INVALID = "invalid"
    """The problem itself is malformed: non-finite data, inconsistent shapes, ``lb > ub``."""
    NOT_APPLICABLE = "not_applicable"
    """The back end does not cover this problem (the closed form when the box binds)."""


@functools.cache
def _identity(n: int) -> np.ndarray:
    eye = np.eye(n)
    eye.flags.writeable = False  # shared by every projection problem; back ends get a copy
    return eye


@dataclass(slots=True)
class Problem:
    """``min 1/2 x^T P x + q^T x  s.t.  G x <= h,  A x = b,  lb <= x <= ub`` (dense arrays)."""

    P: np.ndarray
    """Cost matrix (n, n), symmetric positive definite."""
    q: np.ndarray
    """Cost vector (n,)."""
    G: np.ndarray | None = None
    """Inequality rows (m, n)."""
    h: np.ndarray | None = None
    """Inequality right-hand sides (m,)."""
    A: np.ndarray | None = None
    """Equality rows (k, n)."""
    b: np.ndarray | None = None
    """Equality right-hand sides (k,)."""
    lb: np.ndarray | None = None
    """Lower bounds (n,)."""
    ub: np.ndarray | None = None
    """Upper bounds (n,)."""
    nominal: np.ndarray | None = None
    """Set by :meth:`projection` only: the problem is the projection of this point (``P = I``,
    ``q = -nominal``), and the closed form applies to it."""

    @classmethod
    def projection(cls, nominal: np.ndarray, *, G: np.ndarray | None = None, h: np.ndarray | None = None,
                   A: np.ndarray | None = None, b: np.ndarray | None = None,
                   lb: np.ndarray | None = None, ub: np.ndarray | None = None) -> Problem:
        """``min ||x - nominal||^2`` (halved) under the given constraints."""
        nominal = np.asarray(nominal, dtype=float)
        return cls(_identity(nominal.shape[0]), -nominal, G, h, A, b, lb, ub, nominal)

    @property
    def dim(self) -> int:
        return int(self.q.shape[0])

    def violation(self, x: np.ndarray) -> float:
        """The largest constraint violation of ``x`` (0 when feasible; NaN when ``x`` or the data
        are not finite, so that a comparison with a tolerance fails)."""
        parts = [np.zeros(1)]
        if self.G is not None:
            parts.append(self.G @ x - self.h)
        if self.A is not None:
            parts.append(np.abs(self.A @ x - self.b))
        if self.lb is not None:
            parts.append(self.lb - x)
        if self.ub is not None:
            parts.append(x - self.ub)
        residuals = np.concatenate(parts)
        if np.isnan(residuals).any() or not np.isfinite(x).all():
            return math.nan
        return float(residuals.max())

    def tolerance(self) -> float:
        """The violation accepted as feasible: :data:`FEASIBILITY_TOL` scaled by the largest row norm."""
        rows = [m for m in (self.G, self.A) if m is not None and m.size]
        scale = max([1.0] + [float(np.abs(m).sum(axis=1).max()) for m in rows])
        return FEASIBILITY_TOL * scale

    def invalid(self) -> str | None:
        """Why the problem is malformed, or None (plain Python on the entries: the problems are small,
        and a numpy reduction costs more than the whole check; data beyond 1e300 counts as non-finite)."""
        if self.q.ndim != 1:
            return f"q has shape {self.q.shape}, expected (n,)"
        n = self.q.shape[0]
        if self.P.shape != (n, n):
            return f"P has shape {self.P.shape}, expected ({n}, {n})"
        total = sum(self.q.tolist()) + (0.0 if self.P is _identity(n) else sum(self.P.ravel().tolist()))
        for rows, rhs, name in ((self.G, self.h, "G, h"), (self.A, self.b, "A, b")):
            if (rows is None) != (rhs is None):
                return f"{name}: one is given without the other"
            if rows is not None:
                if rows.ndim != 2 or rows.shape[1] != n or rhs.shape != (rows.shape[0],):
                    return f"{name} have shapes {rows.shape}, {rhs.shape}; expected (m, {n}), (m,)"
                total += sum(rows.ravel().tolist()) + sum(rhs.tolist())
        if not math.isfinite(total):
            return "non-finite problem data (NaN or inf in P, q, G, h, A or b)"
        lo = None if self.lb is None else self.lb.tolist()
        hi = None if self.ub is None else self.ub.tolist()
        for bound in (lo, hi):
            if bound is not None and (len(bound) != n or any(math.isnan(v) for v in bound)):
                return f"a bound has {len(bound)} entries or NaN ones; expected {n} numbers"
        if lo is not None and hi is not None and any(lower > upper for lower, upper in zip(lo, hi)):
            return f"lb > ub at index {next(i for i, (lower, upper) in enumerate(zip(lo, hi)) if lower > upper)}"
        return None


@dataclass(slots=True)
class Solution:
    """What :func:`solve` returns (the qpsolvers ``Solution`` habit)."""

    status: QPStatus
    """What was found; only :attr:`QPStatus.OPTIMAL` may be executed."""
    x: np.ndarray | None
    """The point found (None when none was, e.g. OSQP's infeasibility certificate is not an x)."""
    solver: str
    """The back end that answered (the last one tried)."""
    violation: float = math.nan
    """The largest constraint violation of ``x``, measured here (the primal residual); the closed
    form reports 0: its point is checked against every row and bound to rounding (1e-12)."""
    solve_time: float = 0.0
    """Seconds in :func:`solve`, every back end tried included."""
    message: str = ""
    """Why, when the status is not OPTIMAL (the back end's words, and what OSQP printed)."""

    @property
    def found(self) -> bool:
        """Whether ``x`` is the optimum (``status is OPTIMAL``)."""
        return self.status is QPStatus.OPTIMAL


def _dot(u: list[float], v: list[float]) -> float:
    return sum(map(operator.mul, u, v))


def _feasible(y: list[float], rows: list[list[float]], rhs: list[float], lo: list[float] | None,
              hi: list[float] | None, skip: int = -1) -> bool:
    """``y`` meets the rows (all but ``skip``) and the box, to rounding."""
    if lo is not None:
        for v, bound in zip(y, lo):
            if v < bound - 1e-12:
                return False
    if hi is not None:
        for v, bound in zip(y, hi):
            if v > bound + 1e-12:
                return False
    for i, (r, c) in enumerate(zip(rows, rhs)):
        if i != skip and _dot(r, y) - c > 1e-12 * (1.0 + abs(c)):
            return False
    return True


def _optimal(y: list[float], lo: list[float] | None, hi: list[float] | None) -> Solution:
    if lo is not None:
        y = list(map(max, y, lo))
    if hi is not None:
        y = list(map(min, y, hi))
    return Solution(QPStatus.OPTIMAL, np.array(y), "closed_form", 0.0)


def _not_applicable(why: str) -> Solution:
    return Solution(QPStatus.NOT_APPLICABLE, None, "closed_form", message=why)


def closed_form(problem: Problem) -> Solution:
    """The projection's closed form (see the module docstring); NOT_APPLICABLE when it does not cover it.

    A violated row that cannot be met anywhere in the box (``min over the box of g^T x > h``)
    proves the problem INFEASIBLE. Plain Python on lists: for the filters' two to seven
    variables it is several times faster than numpy's per-call overhead."""
    x0 = problem.nominal
    if x0 is None:
        return _not_applicable("not a projection problem")
    x = x0.tolist()
    lo = None if problem.lb is None else problem.lb.tolist()
    hi = None if problem.ub is None else problem.ub.tolist()
    rows = [] if problem.G is None else problem.G.tolist()
    rhs = [] if problem.h is None else problem.h.tolist()
    if problem.A is not None and len(problem.A):
        if len(problem.A) > 1:
            return _not_applicable("more than one equality row")
        a, beta = problem.A[0].tolist(), float(problem.b[0])
        nn = _dot(a, a)
        if nn < _TINY:  # a zero row: 0 = beta
            if abs(beta) > 1e-12:
                return Solution(QPStatus.INFEASIBLE, None, "closed_form",
                                message=f"zero equality row with rhs {beta:g}")
            y = x
        else:
            step = (_dot(a, x) - beta) / nn
            y = [v - step * w for v, w in zip(x, a)]
        return _optimal(y, lo, hi) if _feasible(y, rows, rhs, lo, hi) else _not_applicable("the box or a row binds")
    excess = [_dot(r, x) - c for r, c in zip(rows, rhs)]
    violated = [i for i, e in enumerate(excess) if e > 0.0]
    if not violated:
        if _feasible(x, rows, rhs, lo, hi):
            return Solution(QPStatus.OPTIMAL, x0, "closed_form", 0.0)  # the nominal itself
        clipped = _optimal(x, lo, hi)  # outside the box only: the clipped point, if it keeps the rows
        if _feasible(clipped.x.tolist(), rows, rhs, lo, hi):
            return clipped
    for i in violated:
        r, c = rows[i], rhs[i]
        if lo is not None and hi is not None and sum(map(min, map(operator.mul, r, lo), map(operator.mul, r, hi))) > c:
            return Solution(QPStatus.INFEASIBLE, None, "closed_form",
                            message=f"inequality row {i} cannot be met anywhere in the box")
        nn = _dot(r, r)
        if nn < _TINY:  # 0 <= c < 0 without a box
            return Solution(QPStatus.INFEASIBLE, None, "closed_form",
                            message=f"zero inequality row {i} with rhs {c:g} < 0")
        step = excess[i] / nn
        y = [v - step * w for v, w in zip(x, r)]
        if _feasible(y, rows, rhs, lo, hi, skip=i):  # row i holds with equality by construction
            return _optimal(y, lo, hi)
    return _not_applicable("the box binds or several rows are active")


@functools.cache
def _libc() -> Any:
    return ctypes.CDLL(None)


class _QuietStdout:
    """Silence OSQP: it prints through Python's ``sys.stdout`` (``PySys_WriteStdout``) and from C
    to file descriptor 1; both are redirected, and what was printed is kept in ``text``."""

    def __enter__(self) -> Self:
        sys.stdout.flush()
        self._python = io.StringIO()
        self._saved_stdout, sys.stdout = sys.stdout, self._python
        self._file = tempfile.TemporaryFile(mode="w+b")
        self._saved = os.dup(1)
        os.dup2(self._file.fileno(), 1)
        self.text = ""
        return self

    def __exit__(self, *exc: object) -> None:
        _libc().fflush(None)  # C stdio buffers: flush them into the scratch file
        os.dup2(self._saved, 1)
        os.close(self._saved)
        sys.stdout = self._saved_stdout
        with self._file:
            self._file.seek(0)
            printed = self._file.read().decode(errors="replace")
        self.text = (self._python.getvalue() + printed).strip()


@functools.cache
def _installed() -> frozenset[str]:
    import qpsolvers  # imported on first use: most filter calls never reach a QP

    return frozenset(qpsolvers.available_solvers)


def installed_qp_solvers() -> list[str]:
    """The qpsolvers back ends installed here."""
    return sorted(_installed())


def check_solver(solver: str) -> None:
    """Raise :class:`SolverError` (with an install hint) unless ``solver`` is a usable back end."""
    if solver == "closed_form":
        return
    if solver not in _installed():
        available = installed_qp_solvers()
        raise SolverError(f"QP solver {solver!r} is not installed; installed: {', '.join(available) or 'none'}; "
                          f"back ends safectrl knows: closed_form, {', '.join(QP_SOLVERS)}. "
                          f"Install it with: pip install qpsolvers {solver}  (e.g. pip install daqp)")


def qpsolvers_backend(problem: Problem, *, solver: str) -> Solution:
    """One qpsolvers back end, with :data:`QP_OPTIONS`; OSQP silenced; x checked here."""
    import qpsolvers

    P, G, A = (None if m is None else np.array(m, dtype=float) for m in (problem.P, problem.G, problem.A))
    if solver == "osqp":  # OSQP takes sparse matrices (qpsolvers converts, and warns, otherwise)
        import scipy.sparse as sp

        P, G, A = (None if m is None else sp.csc_matrix(m) for m in (P, G, A))
    qp = qpsolvers.Problem(P, problem.q, G, problem.h, A, problem.b, problem.lb, problem.ub)
    quiet = _QuietStdout() if solver == "osqp" else contextlib.nullcontext()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            with quiet:
                out = qpsolvers.solve_problem(qp, solver=solver, **QP_OPTIONS.get(solver, {}))
        except Exception as exc:  # noqa: BLE001 - a back end's own error is a failure, never a pass
            printed = getattr(quiet, "text", "")
            text = f"{solver} raised {type(exc).__name__}: {exc}" + (f" (printed: {printed})" if printed else "")
            return Solution(QPStatus.FAILED, None, solver, message=text)
    printed = getattr(quiet, "text", "")
    said = "; ".join(str(w.message) for w in caught if "raise_error" not in str(w.message))
    info = out.extras.get("info") if isinstance(getattr(out, "extras", None), dict) else None
    said = "; ".join(s for s in (said, str(getattr(info, "status", "") or ""), printed) if s)
    if not out.found or out.x is None:
        status = (QPStatus.INFEASIBLE if ("infeasib" in said.lower() or "inconsistent" in said.lower())
                  else QPStatus.FAILED)
        return Solution(status, None, solver, message=said or f"{solver} found no solution and said nothing more")
    x = np.asarray(out.x, dtype=float)
    violation = problem.violation(x)
    if not math.isfinite(violation):
        return Solution(QPStatus.FAILED, None, solver, message=f"{solver} returned a non-finite x")
    if violation > problem.tolerance():
        return Solution(QPStatus.INACCURATE, x, solver, violation,
                        message=f"{solver} returned a point violating a constraint by {violation:.2e}")
    return Solution(QPStatus.OPTIMAL, x, solver, violation)


BACKENDS: dict[str, Callable[[Problem], Solution]] = {
    "closed_form": closed_form,
    **{name: functools.partial(qpsolvers_backend, solver=name) for name in QP_SOLVERS},
}
"""Every back end :func:`solve` dispatches to, by name."""


def solve(problem: Problem, solver: str | Sequence[str] = "daqp") -> Solution:
    """Solve ``problem`` with the named back end, or with several tried in order: the next one is
    tried only while the previous answered :attr:`QPStatus.NOT_APPLICABLE` (a failure is not
    retried elsewhere: it is reported). A malformed problem is :attr:`QPStatus.INVALID`, unsolved.

    >>> solve(Problem.projection(np.array([1.0, 1.0]), G=np.array([[1.0, 0.0]]), h=np.array([0.0])),
    ...       ("closed_form", "daqp")).x
    array([0., 1.])
    """
    names = (solver,) if isinstance(solver, str) else tuple(solver)
    t0 = time.perf_counter()
    reason = problem.invalid()
    if reason is not None:
        return Solution(QPStatus.INVALID, None, names[0], solve_time=time.perf_counter() - t0, message=reason)
    solution = Solution(QPStatus.NOT_APPLICABLE, None, "none", message="no back end named")
    for name in names:
        backend = BACKENDS.get(name)
        if backend is None:
            raise SolverError(f"unknown QP back end {name!r}; known: {', '.join(BACKENDS)}")
        if name != "closed_form":
            check_solver(name)
        solution = backend(problem)
        if solution.status is not QPStatus.NOT_APPLICABLE:
            break
    solution.solve_time = time.perf_counter() - t0
    return solution
