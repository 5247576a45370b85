"""The QP safety layer of Dalal et al. (2018), "Safe Exploration in Continuous Action Spaces".

Each constraint ``i`` has a measured value ``c_i(s)`` that must stay under a bound ``C_i``; here
``c_i(p) = -h_i(p)``, minus the signed distance of the tool tip to constraint region ``i``, so
``c_i <= C_i = -margin`` keeps the tip ``margin`` away from every region. A network learns the
linear model of the next value,

    c_i(s') ~ c_i(s) + g_i(s)^T a,

from logged transitions (``fit``, a least-squares loss), and the layer corrects the nominal action

    min ||a - a_g||^2   s.t.   c_i(s) + g_i(s)^T a <= C_i  for every i   (and -1 <= a <= 1).

With one constraint the correction has Dalal's closed form,
``a = a_g - lambda g``, ``lambda = max(0, (g^T a_g + c - C) / (g^T g))``; with several (which
safe-control-gym does not handle) it is a QP solved with qpsolvers. The network's forward pass is
done in numpy from its weights (a torch call costs more than the whole budget); it is tested
against torch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from safectrl.errors import ConfigError
from safectrl.control.filters import FALLBACKS, FilterResult, Projection, _check_solver


@dataclass(frozen=True)
class SafetyLayerConfig:
    """Training of the constraint-sensitivity network."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of g(s)."""
    lr: float = 1e-3
    """Adam learning rate."""
    updates: int = 5000
    """Gradient steps (on circumnavigation, held-out R^2 of the linear model: 0.92 after 2000,
    0.98 after 5000; the exact linearisation reaches 0.99)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    seed: int = 0
    """Seed of the initialisation and of the batches."""


class SensitivityModel(torch.nn.Module):
    """``g(p)``: for each of ``m`` constraints, the gradient of its next value w.r.t. the action."""

    def __init__(self, dim: int, n_constraints: int, hidden: tuple[int, ...], low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.dim, self.m = dim, n_constraints
        layers: list[torch.nn.Module] = []
        width = dim
        for h in hidden:
            layers += [torch.nn.Linear(width, h, dtype=torch.float64), torch.nn.Tanh()]
            width = h
        layers.append(torch.nn.Linear(width, dim * n_constraints, dtype=torch.float64))
        self.net = torch.nn.Sequential(*layers)
        self.register_buffer("centre", torch.as_tensor((low + high) / 2, dtype=torch.float64))
        self.register_buffer("half_width", torch.as_tensor((high - low) / 2, dtype=torch.float64))
        self._numpy: list[tuple[np.ndarray, np.ndarray]] | None = None

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        out = self.net((p - self.centre) / self.half_width)
        return out.reshape(*p.shape[:-1], self.m, self.dim)

    def freeze_numpy(self) -> None:
        """Copy the weights out for :meth:`numpy_forward` (after training)."""
        linear = [m for m in self.net if isinstance(m, torch.nn.Linear)]
        self._numpy = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy()) for m in linear]
        self._c = self.centre.numpy().copy()
        self._inv_half = 1.0 / self.half_width.numpy()

    def numpy_forward(self, p: np.ndarray) -> np.ndarray:
        """``g(p)`` for one point, shape ``(m, dim)``: the fast path (numpy matrix-vector products)."""
        if self._numpy is None:
            self.freeze_numpy()
        x = (p - self._c) * self._inv_half
        layers = self._numpy
        for w, b in layers[:-1]:
            x = np.tanh(w @ x + b)
        w, b = layers[-1]
        return (w @ x + b).reshape(self.m, self.dim)


def constraint_values(constraint_set: Any, p: np.ndarray) -> np.ndarray:
    """``c_i(p) = -h_i(p)`` for every region of a constraint set (points ``(..., dim)``)."""
    return -np.stack([s.signed_distance(p) for s in constraint_set.shapes], axis=-1)


def fit_sensitivity(p: np.ndarray, a: np.ndarray, p_next: np.ndarray, constraint_set: Any, workspace: tuple,
                    config: SafetyLayerConfig = SafetyLayerConfig()) -> tuple[SensitivityModel, list[float]]:
    """Learn ``g`` from logged transitions ``(p, a, p_next)`` by least squares on
    ``c(p_next) - c(p) - g(p) a``. Returns the model and the loss history (every 100 steps)."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    c, c_next = constraint_values(constraint_set, p), constraint_values(constraint_set, p_next)
    model = SensitivityModel(p.shape[1], c.shape[1], config.hidden, np.asarray(workspace[0]), np.asarray(workspace[1]))
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    P, A = torch.as_tensor(p), torch.as_tensor(a)
    dC = torch.as_tensor(c_next - c)
    losses = []
    for step in range(config.updates):
        idx = torch.as_tensor(rng.integers(0, len(P), size=config.batch_size))
        pred = (model(P[idx]) @ A[idx].unsqueeze(-1)).squeeze(-1)
        loss = torch.mean((dC[idx] - pred) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == config.updates - 1:
            losses.append(loss.item())
    model.eval()
    model.freeze_numpy()
    return model, losses


class SafetyLayer:
    """The safety layer as a :class:`~safectrl.filters.SafetyFilter`.

    Args:
        model: the learned sensitivities (:func:`fit_sensitivity`).
        constraint_set: the task's constraints; each region's value is measured at the state.
        margin: every region's bound is ``C_i = -margin``.
        solver: qpsolvers back end for several active constraints or a binding box;
            ``"closed_form"`` uses only Dalal's one-constraint closed form.
        fallback: ``"brake"`` or ``"raise"`` when the correction is infeasible or fails.
    """

    def __init__(self, model: SensitivityModel, constraint_set: Any, *, margin: float = 0.05,
                 solver: str = "daqp", fallback: str = "brake") -> None:
        if fallback not in FALLBACKS:
            raise ConfigError(f"fallback {fallback!r} is not one of {FALLBACKS}")
        if not math.isfinite(margin):
            raise ConfigError(f"margin must be finite, got {margin}")
        _check_solver(solver)
        self.model, self.cs, self.bound = model, constraint_set, -float(margin)
        self.dim, self.solver, self.fallback = model.dim, solver, fallback
        self.projection = Projection(self.dim, solver=solver if solver != "closed_form" else "closed_form", fallback=fallback)
        self.calls = self.interventions = self.fallbacks = 0

    def reset(self) -> None:
        """No per-episode state."""

    def correct(self, a_g: np.ndarray, c: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, str, str | None]:
        """The correction for measured values ``c`` (m,) and sensitivities ``g`` (m, dim)."""
        if len(c) == 1:  # one constraint: scalar logic, Dalal's closed form
            slack0 = self.bound - float(c[0])
            if float(g[0] @ a_g) <= slack0:
                return a_g, "pass", None
            return self.projection.solve(a_g, g[0], slack0, equality=False)
        slack = self.bound - c  # g_i^T a <= slack_i
        violated = g @ a_g > slack
        if not violated.any():
            return a_g, "pass", None
        if violated.sum() == 1 and (len(c) == 1 or self.solver == "closed_form"):
            i = int(np.flatnonzero(violated)[0])
            return self.projection.solve(a_g, g[i], float(slack[i]), equality=False)
        return self._qp(a_g, g, slack)

    def _qp(self, a_g: np.ndarray, g: np.ndarray, slack: np.ndarray) -> tuple[np.ndarray, str, str | None]:
        import qpsolvers

        if self.solver == "closed_form":
            return self.projection._fail("several active constraints need a QP solver")
        problem = qpsolvers.Problem(np.eye(self.dim), -a_g, g, slack, None, None, self.projection.lo, self.projection.hi)
        try:
            solution = qpsolvers.solve_problem(problem, solver=self.solver)
        except Exception as exc:
            return self.projection._fail(f"{self.solver} raised {type(exc).__name__}: {exc}")
        x = solution.x
        if not solution.found or x is None or not np.all(np.isfinite(x)) or np.any(g @ x - slack > 1e-6):
            return self.projection._fail(f"{self.solver} found no feasible correction")
        return np.clip(x, -1.0, 1.0), "qp", None

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        a_g = np.minimum(np.maximum(np.asarray(action, dtype=float), -1.0), 1.0)
        p = obs[: self.dim]
        c = np.array([-s.point_distance(p) for s in self.cs.shapes])
        g = self.model.numpy_forward(p)
        action_out, status, fallback = self.correct(a_g, c, g)
        self.calls += 1
        changed = action_out is not a_g
        self.interventions += int(changed)
        self.fallbacks += int(fallback is not None)
        return FilterResult(action_out, changed, float(c.max()), status, time.perf_counter() - t0, fallback)
