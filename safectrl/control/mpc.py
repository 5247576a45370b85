"""Nonlinear MPC over the tool-tip model, in CasADi, solved by fatrop or IPOPT.

Model -> problem -> solver, each built once:

- model: the env's own tool-tip model, state ``p`` (task units, dim 2 or 3), input ``a`` in
  ``[-1, 1]^dim``, ``p_{k+1} = p_k + max_step * a_k`` (``task.dynamics.max_step``);
- problem: over a horizon of ``N`` steps, minimise ``sum_{k=1}^{N-1} w_s |p_k - t|^2 +
  w_N |p_N - t|^2 + w_a sum_{k=0}^{N-1} |a_k|^2`` subject to the dynamics, ``p_0`` = the measured
  tip, the workspace box and one safety constraint at every stage ``k = 1..N``:

  * :func:`mpc` (the oracle): the task's analytic signed distance ``h(p_k) >= margin``, from
    ``task.constraint_set().casadi_expression`` -- the definition the env itself uses;
  * :func:`mpc_critic`: a learned critic ``G(p_k) <= xi``, any ``casadi.Function`` ``p (dim, 1)
    -> (G (1, 1), dG (dim, 1))`` (``safectrl.critic.to_casadi``).

- solver: a raw ``nlpsol`` (no Opti: less Python per call) whose only parameter is the target;
  ``p_0`` enters as equal bounds. Variables and constraints are ordered stage by stage (``x0, u0,
  x1, u1, ..., xN``; dynamics ``x_{k+1} - x_k - s u_k`` then the stage constraint), and fatrop is
  given that structure explicitly (``structure_detection="manual"``).

Each :meth:`MPCController.act` only sets bounds and the target, warm-starts from the previous
solution shifted by one step (a cold solve starts from the shortest grid path through the safe
set, ``initial_guess="geodesic"``), and solves. The cost is local: behind navigation's wall a
horizon of 20 stops at the wall's face (a local minimum of the distance; safe, never arriving),
and about 100 steps, enough to see round the wall, are needed from every start. The solver status
is checked on every call: a failure
takes the configured fallback (``"brake"``: the zero action; ``"raise"``:
:class:`~safectrl.errors.SolverError`), and is counted in :attr:`MPCController.stats`.

The target is ``obs[2*dim:3*dim]``; on grasp tasks (debridement) the controller first steers to the
tissue (from the observation) and, once it is grasped, to the target.
"""

from __future__ import annotations

import statistics
import time
import typing
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import casadi as ca
import numpy as np

from safectrl import tasks as _tasks
from safectrl.control.filters import Fallback
from safectrl.defaults import FILTER_XI
from safectrl.errors import ConfigError, SolverError
from safectrl.stopping import check_stop
from safectrl.tasks.geodesic import FreeGrid
from safectrl.tasks.spec import TaskSpec
from safectrl.validation import POSITIVE, Checked, in_range

Solver = Literal["fatrop", "ipopt"]
"""The MPC's NLP solvers: fatrop (structure-exploiting interior point) or IPOPT (the reference)."""
SOLVERS: tuple[str, ...] = typing.get_args(Solver)
InitialGuess = Literal["geodesic", "line", "hold"]
"""The guess of a cold solve (:attr:`MPCConfig.initial_guess`)."""
GUESSES: tuple[str, ...] = typing.get_args(InitialGuess)


@dataclass(frozen=True)
class MPCConfig(Checked):
    """Settings of one MPC controller, frozen once the solver is built."""

    horizon: int = field(default=20, metadata=in_range(1))
    """N: control steps planned ahead (the safety constraint holds at stages 1..N)."""
    solver: Solver = "fatrop"
    """``"fatrop"`` (structure-exploiting interior point) or ``"ipopt"`` (the reference)."""
    margin: float = 0.02
    """``mpc``: required clearance ``h(p_k) >= margin`` (task units; 0.02 is one full step)."""
    xi: float = FILTER_XI
    """``mpc_critic``: risk threshold, ``G(p_k) <= xi`` (default: :data:`safectrl.defaults.FILTER_XI`)."""
    stage_weight: float = field(default=1.0, metadata=in_range(0.0))
    """Weight of the squared distance to the target at stages 1..N-1."""
    terminal_weight: float = field(default=10.0, metadata=in_range(0.0))
    """Weight of the squared distance to the target at stage N."""
    input_weight: float = field(default=1e-3, metadata=in_range(0.0))
    """Weight of ``|a_k|^2`` (a small penalty: it picks the smallest of equally good inputs)."""
    max_iter: int = field(default=100, metadata=in_range(1))
    """Iteration limit of the solver; reaching it is a failure."""
    tol: float = field(default=1e-6, metadata=POSITIVE)
    """Convergence tolerance (optimality error) of the solver. Tighter (1e-8) makes IPOPT cycle
    now and then where the plan wraps round a box corner (the signed distance is only C^1 there)."""
    constr_viol_tol: float = field(default=1e-6, metadata=POSITIVE)
    """Largest constraint violation accepted at convergence (task units; well inside ``margin``)."""
    warm_start: bool = True
    """Start each solve from the previous solution shifted by one step (else from ``initial_guess``)."""
    initial_guess: InitialGuess = "geodesic"
    """The guess of a cold solve (first step, after a failure, without warm start): ``"geodesic"``,
    the shortest path on a grid through the safe set the MPC constrains to (the analytic one for
    ``mpc``, the critic's for ``mpc_critic``), which picks a way round the obstacle; ``"line"``,
    a straight line to the target at full speed; ``"hold"``, stay at ``p_0`` (feasible, but the
    solver then finds the nearest local optimum, which can be stuck on an obstacle)."""
    guess_grid: int = field(default=41, metadata=in_range(3))
    """``"geodesic"``: grid points per axis over the workspace (41: 0.05 task units apart)."""
    mu_init: float = field(default=1e-3, metadata=POSITIVE)
    """Initial barrier parameter of both interior-point solvers (default 0.1 in both; smaller
    suits warm starts, which begin near the solution)."""
    ipopt_warm_start_init_point: bool = True
    """IPOPT: use the shifted multipliers too (``warm_start_init_point``) when warm-starting."""
    workspace_bounds: bool = True
    """Keep the planned states inside the task's workspace box (the env clips the tip to it)."""
    fallback: Fallback = "brake"
    """On a solver failure: ``"brake"`` returns the zero action (the tip holds still), ``"raise"``
    raises :class:`~safectrl.errors.SolverError` with the solver's status."""


@dataclass(frozen=True)
class MPCSolution:
    """One solve: the first action and what the solver said."""

    action: np.ndarray
    """The action to apply (the zero action after a failure with ``fallback="brake"``)."""
    success: bool
    status: str
    """The solver's return status (IPOPT's name, or fatrop's return code)."""
    iterations: int
    solve_time: float
    """Seconds of the whole call (bounds, warm start, solve, status check)."""
    states: np.ndarray
    """Planned states, shape ``(N + 1, dim)``, and inputs, ``(N, dim)``: the last iterate, even on failure."""
    inputs: np.ndarray
    fallback: bool = False


@dataclass(frozen=True)
class MPCStats:
    """Counters of one controller since it was built."""

    solves: int
    failures: int
    """Solves whose status was not success (including solver exceptions)."""
    fallbacks: int
    """Failures answered by the brake action (with ``fallback="raise"`` this stays 0)."""
    median_solve_time: float
    """Median seconds per ``act`` (NaN before the first one)."""
    median_iterations: float


class _Problem:
    """The NLP, built once: symbols, stage-ordered layout, bounds and the fatrop structure."""

    def __init__(self, spec: TaskSpec, cfg: MPCConfig, critic: ca.Function | None) -> None:
        dim, N, s = spec.dim, cfg.horizon, spec.dynamics.max_step
        self.dim, self.N = dim, N
        if critic is not None:
            _check_critic(critic, dim)
        # SX throughout: a critic that is not SX itself (a callback, an external) enters as a call node
        X = [ca.SX.sym(f"x{k}", dim) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", dim) for k in range(N)]
        t = ca.SX.sym("target", dim)

        def safety(p: Any) -> Any:
            if critic is None:
                return spec.constraint_set().casadi_expression(p)
            return critic.call([p])[0]

        w, g, f = [], [], 0
        for k in range(N):
            w += [X[k], U[k]]
            g.append(X[k + 1] - X[k] - s * U[k])  # gap-closing form x_{k+1} - F(x_k, u_k) (fatrop)
            if k > 0:
                g.append(safety(X[k]))
                f += cfg.stage_weight * ca.sumsqr(X[k] - t)
            f += cfg.input_weight * ca.sumsqr(U[k])
        w.append(X[N])
        g.append(safety(X[N]))
        f += cfg.terminal_weight * ca.sumsqr(X[N] - t)
        self.nlp = {"x": ca.vertcat(*w), "p": t, "f": f, "g": ca.vertcat(*g)}
        self.structure = {"N": N, "nx": [dim] * (N + 1), "nu": [dim] * N + [0], "ng": [0] + [1] * N}

        # index maps into w = [x0 u0 x1 u1 ... xN] and g = [dyn0 dyn1 h1 dyn2 h2 ... h_N]
        stride = 2 * dim
        self.ix = np.array([[k * stride + i for i in range(dim)] for k in range(N + 1)])
        self.iu = np.array([[k * stride + dim + i for i in range(dim)] for k in range(N)])
        nw = N * stride + dim
        lbx, ubx = np.full(nw, -np.inf), np.full(nw, np.inf)
        lbx[self.iu], ubx[self.iu] = -1.0, 1.0
        if cfg.workspace_bounds:
            lbx[self.ix[1:]] = np.array(spec.workspace.low)
            ubx[self.ix[1:]] = np.array(spec.workspace.high)
        self.lbx, self.ubx = lbx, ubx
        ng = N * (dim + 1)
        dyn = [np.arange(dim)] + [dim + (j - 1) * (dim + 1) + np.arange(dim) for j in range(1, N)]
        ih = np.array([dim + (j - 1) * (dim + 1) + dim for j in range(1, N)] + [ng - 1])  # h(x_1..x_N)
        self.lbg, self.ubg = np.zeros(ng), np.zeros(ng)
        if critic is None:
            self.lbg[ih], self.ubg[ih] = cfg.margin, np.inf
        else:
            self.lbg[ih], self.ubg[ih] = -np.inf, cfg.xi
        # warm start by one stage: stage k takes stage k+1's values, the last stage repeats
        self.shift_w = np.empty(nw, dtype=int)
        self.shift_g = np.empty(ng, dtype=int)
        for k in range(N + 1):
            self.shift_w[self.ix[k]] = self.ix[min(k + 1, N)]
        for k in range(N):
            self.shift_w[self.iu[k]] = self.iu[min(k + 1, N - 1)]
            self.shift_g[dyn[k]] = dyn[min(k + 1, N - 1)]
            self.shift_g[ih[k]] = ih[min(k + 1, N - 1)]

    def options(self, cfg: MPCConfig) -> dict[str, Any]:
        common = {"print_time": False, "error_on_fail": False}
        if cfg.solver == "fatrop":
            return {**common, "structure_detection": "manual", **self.structure,
                    "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol,
                               "constr_viol_tol": cfg.constr_viol_tol, "mu_init": cfg.mu_init}}
        ipopt = {"print_level": 0, "sb": "yes", "max_iter": cfg.max_iter, "tol": cfg.tol,
                 "constr_viol_tol": cfg.constr_viol_tol, "mu_init": cfg.mu_init,
                 "acceptable_iter": 0}  # no "solved to acceptable level": converged or failed
        if cfg.warm_start and cfg.ipopt_warm_start_init_point:
            ipopt.update(warm_start_init_point="yes", warm_start_bound_push=1e-6,
                         warm_start_mult_bound_push=1e-6)
        return {**common, "ipopt": ipopt}


def _check_critic(critic: Any, dim: int) -> None:
    ok = isinstance(critic, ca.Function) and critic.n_in() == 1 and critic.size_in(0) == (dim, 1)
    if not (ok and critic.n_out() >= 1 and critic.size_out(0) == (1, 1)):
        raise ConfigError(f"the critic must be a casadi.Function p ({dim}, 1) -> (G (1, 1), dG ({dim}, 1)), "
                          f"got {critic!r}; build one with safectrl.critic.to_casadi")
    p = ca.SX.sym("p", dim)
    try:  # the solvers need first and second derivatives of G
        ca.hessian(critic.call([p])[0], p)
    except RuntimeError as exc:
        raise ConfigError(f"critic {critic.name()!r} cannot be differentiated by CasADi (a casadi.external compiled "
                          "without its derivative functions?); pass the expression (to_casadi(critic)) or compile "
                          f"its derivatives too: {str(exc).splitlines()[-1]}") from None


class MPCController:
    """Receding-horizon controller: ``act(obs) -> action``; see the module docstring.

    Args:
        task: a task name, a task TOML path or a :class:`~safectrl.tasks.TaskSpec`.
        config: an :class:`MPCConfig` (default settings if None).
        critic: None for the analytic oracle ``h(p) >= margin``; else a ``casadi.Function``
            ``p (dim, 1) -> (G, dG)`` giving the constraint ``G(p) <= xi``.
    """

    def __init__(self, task: str | TaskSpec, config: MPCConfig | None = None,
                 critic: ca.Function | None = None) -> None:
        self.task = task if isinstance(task, TaskSpec) else _tasks.load(task)
        self.config = config or MPCConfig()
        self.dim = self.task.dim
        self.constraint = "analytic" if critic is None else "critic"
        self.problem = _Problem(self.task, self.config, critic)
        self._critic = critic
        self._planner: FreeGrid | None = None
        try:
            self._solver = ca.nlpsol("mpc", self.config.solver, self.problem.nlp, self.problem.options(self.config))
        except RuntimeError as exc:
            raise SolverError(f"could not build the {self.config.solver} solver for task {self.task.name!r}: "
                              f"{exc}") from exc
        self._max_step = self.task.dynamics.max_step
        n_shapes = len(self.task.constraints) if self.dim == 3 else 0
        self._tissue_slice = slice(3 * self.dim + 3 * n_shapes, 3 * self.dim + 3 * n_shapes + self.dim)
        self._lbx, self._ubx = self.problem.lbx.copy(), self.problem.ubx.copy()
        self._times: list[float] = []
        self._iters: list[int] = []
        self._failures = self._fallbacks = 0
        self.last_solve_time = float("nan")
        self.last_solution: MPCSolution | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (call at each episode start); the counters are kept."""
        self._w: np.ndarray | None = None
        self._lam_x = self._lam_g = np.zeros(0)

    def goal(self, obs: np.ndarray) -> np.ndarray:
        """Where to steer: the target ``obs[2dim:3dim]``; on grasp tasks the tissue until grasped."""
        d = self.dim
        if self.task.grasp is not None and obs[-1] < 0.5:
            return obs[self._tissue_slice]
        return obs[2 * d:3 * d]

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The first planned action for observation ``obs`` (see :meth:`solve`)."""
        obs = np.asarray(obs, dtype=float)
        return self.solve(obs[: self.dim], self.goal(obs)).action

    def solve(self, p0: np.ndarray, target: np.ndarray) -> MPCSolution:
        """Plan from tip position ``p0`` to ``target``; check the status; apply the fallback."""
        t0 = time.perf_counter()
        pb, d = self.problem, self.dim
        p0 = np.asarray(p0, dtype=float)
        self._lbx[pb.ix[0]] = self._ubx[pb.ix[0]] = p0
        if self.config.warm_start and self._w is not None:
            w0 = self._w[pb.shift_w]
            w0[pb.iu[-1]], w0[pb.ix[0]] = 0.0, p0
            args = {"x0": w0, "lam_x0": self._lam_x[pb.shift_w], "lam_g0": self._lam_g[pb.shift_g]}
        else:
            args = {"x0": self._cold_guess(p0, np.asarray(target, dtype=float))}
        try:
            res = self._solver(p=target, lbx=self._lbx, ubx=self._ubx, lbg=pb.lbg, ubg=pb.ubg, **args)
            check_stop()  # a grid's stop during the solve: CasADi swallows it and returns a half solve
            st = self._solver.stats()
            success, status, iters = bool(st["success"]), str(st["return_status"]), int(st.get("iter_count", -1))
            if self.config.solver == "fatrop":
                status = f"fatrop return code {status} ({st.get('unified_return_status', '?')})"
            w = res["x"].full().ravel()
        except RuntimeError as exc:  # an evaluation error inside the solver (or a stop it turned into one)
            check_stop()
            success, status, iters, w, res = False, f"exception: {exc}", -1, np.full(pb.lbx.size, np.nan), None
        if success and not np.isfinite(w).all():
            success, status = False, f"{status} (non-finite solution)"
        fallback = not success
        if success:
            action = np.clip(w[pb.iu[0]], -1.0, 1.0)
            self._w, self._lam_x, self._lam_g = w, res["lam_x"].full().ravel(), res["lam_g"].full().ravel()
        else:
            self._failures += 1
            self.reset()  # a failed iterate is no warm start
            if self.config.fallback == "raise":
                self._record(t0, iters)
                raise SolverError(f"MPC ({self.config.solver}, task {self.task.name!r}) failed at p={p0.tolist()}, "
                                  f"target={np.asarray(target).tolist()}: solver status {status!r} after {iters} "
                                  f"iterations; use fallback='brake' to hold still instead")
            self._fallbacks += 1
            action = np.zeros(d)
        elapsed = self._record(t0, iters)
        self.last_solution = MPCSolution(action, success, status, iters, elapsed, w[pb.ix], w[pb.iu], fallback)
        return self.last_solution

    def _record(self, t0: float, iters: int) -> float:
        elapsed = time.perf_counter() - t0
        self.last_solve_time = elapsed
        self._times.append(elapsed)
        self._iters.append(iters)
        return elapsed

    def _cold_guess(self, p0: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The guess of a cold solve (``config.initial_guess``), dynamically consistent."""
        pb, s, kind = self.problem, self._max_step, self.config.initial_guess
        w = np.zeros(pb.lbx.size)
        if kind == "hold":
            w[pb.ix] = p0
            return w
        if kind == "geodesic":
            waypoints = self.planner().path(p0, target)
            if waypoints is not None:  # resample the path at one (slightly short) full step apart
                arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
                at = np.minimum(np.arange(pb.N + 1) * 0.999 * s, arc[-1])
                X = np.stack([np.interp(at, arc, waypoints[:, i]) for i in range(self.dim)], axis=1)
                w[pb.ix] = X
                w[pb.iu] = np.diff(X, axis=0) / s
                return w
        p = p0.copy()  # "line" (and "geodesic" when no path exists)
        for k in range(pb.N):
            w[pb.ix[k]] = p
            w[pb.iu[k]] = a = np.clip((target - p) / s, -1.0, 1.0)
            p = p + s * a
        w[pb.ix[pb.N]] = p
        return w

    def planner(self) -> FreeGrid:
        """The grid planner of the ``"geodesic"`` guess, built at first use."""
        if self._planner is None:
            cfg, critic, cs = self.config, self._critic, self.task.constraint_set()

            def safe(P: np.ndarray, spacing: np.ndarray) -> np.ndarray:
                if critic is None:  # inflated: an edge between two free nodes stays clear by margin
                    return cs.signed_distance(P) >= cfg.margin + 0.5 * float(np.linalg.norm(spacing))
                out = critic.map(len(P))(P.T)
                return np.asarray(out[0] if isinstance(out, tuple) else out).ravel() <= cfg.xi

            self._planner = FreeGrid(self.task, cfg.guess_grid, safe)
        return self._planner

    @property
    def stats(self) -> MPCStats:
        times = self._times
        return MPCStats(
            solves=len(times), failures=self._failures, fallbacks=self._fallbacks,
            median_solve_time=statistics.median(times) if times else float("nan"),
            median_iterations=statistics.median(self._iters) if self._iters else float("nan"),
        )


def mpc(task: str | TaskSpec, config: MPCConfig | None = None, **overrides: Any) -> MPCController:
    """The oracle MPC: ``h(p_k) >= margin`` with the task's analytic signed distance.

    ``overrides`` replace fields of ``config`` (e.g. ``mpc("navigation", solver="ipopt")``).
    """
    return MPCController(task, _with(config, overrides))


def mpc_critic(task: str | TaskSpec, critic: ca.Function, config: MPCConfig | None = None,
               **overrides: Any) -> MPCController:
    """MPC with a learned constraint ``G(p_k) <= xi``; ``critic``: ``p (dim, 1) -> (G, dG)``."""
    return MPCController(task, _with(config, overrides), critic=critic)


CONTROLLERS = {"mpc": mpc, "mpc_critic": mpc_critic}
"""The controller catalogue, by method name."""


def _with(config: MPCConfig | None, overrides: dict[str, Any]) -> MPCConfig:
    config = config or MPCConfig()
    try:
        return replace(config, **overrides) if overrides else config
    except TypeError as exc:
        raise ConfigError(f"unknown MPCConfig field in {sorted(overrides)}: {exc}") from None


def safe_starts(task: str | TaskSpec, n: int, *, clearance: float = 0.1, goal_distance: float = 0.2,
                seed: int = 0) -> np.ndarray:
    """``n`` start points drawn uniformly in the workspace with ``h(p) > clearance`` and at least
    ``goal_distance`` from the task's target (seeded), shape (n, dim)."""
    spec = task if isinstance(task, TaskSpec) else _tasks.load(task)
    cs, rng = spec.constraint_set(), np.random.default_rng(seed)
    lo, hi, target = np.array(spec.workspace.low), np.array(spec.workspace.high), np.array(spec.target.position)
    out: list[np.ndarray] = []
    for _ in range(1000 * n):
        p = rng.uniform(lo, hi)
        if cs.point_distance(p) > clearance and np.linalg.norm(p - target) > goal_distance:
            out.append(p)
            if len(out) == n:
                return np.array(out)
    raise ConfigError(f"task {spec.name!r}: could not draw {n} starts with clearance {clearance}")
