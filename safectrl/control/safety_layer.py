"""The QP safety layer of Dalal et al. (2018), "Safe Exploration in Continuous Action Spaces".

Each constraint ``i`` has a measured value ``c_i(s)`` that must stay under a bound ``C_i``; here
``c_i(p) = -h_i(p)``, minus the signed distance of the tool tip to constraint region ``i``, so
``c_i <= C_i = -margin`` keeps the tip ``margin`` away from every region. A network learns the
linear model of the next value,

    c_i(s') ~ c_i(s) + g_i(s)^T a,

from logged transitions (``fit``, a least-squares loss), and the layer corrects the nominal action

    min ||a - a_g||^2   s.t.   c_i(s) + g_i(s)^T a <= C_i  for every i   (and -1 <= a <= 1).

The correction is one :class:`~safectrl.control.qp.Problem` solved by
:func:`~safectrl.control.qp.solve`, like every filter's: with one active constraint it has Dalal's
closed form, ``a = a_g - lambda g``, ``lambda = max(0, (g^T a_g + c - C) / (g^T g))`` (the
``closed_form`` back end, cross-checked against every QP back end); with several (which
safe-control-gym does not handle) or a binding box, a qpsolvers back end solves it. The fallback
and the intervention flag are :class:`~safectrl.control.filters.QPFilter`'s. ``tangent_bias``
(default 0, off) is the deadlock remedy of :mod:`~safectrl.control.filters`, along the tangent
of the most violated constraint.

The network's forward pass is done in numpy from its weights (a torch call costs more than the
whole budget); it is tested against torch. :class:`AnalyticSensitivity` is the exact
linearisation ``g_i = -max_step grad h_i`` of the point embodiment, the layer's oracle.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import torch

from safectrl.control.filters import FilterResult, QPFilter
from safectrl.control.qp import Problem
from safectrl.errors import ConfigError
from safectrl.validation import POSITIVE, Checked, in_range


@dataclass(frozen=True)
class SafetyLayerConfig(Checked):
    """Training of the constraint-sensitivity network."""

    hidden: tuple[int, ...] = field(default=(64, 64), metadata=in_range(1))
    """Hidden layer sizes of g(s) (none: a linear model)."""
    lr: float = field(default=1e-3, metadata=POSITIVE)
    """Adam learning rate."""
    updates: int = field(default=5000, metadata=in_range(0))
    """Gradient steps (on circumnavigation, held-out R^2 of the linear model: 0.92 after 2000,
    0.98 after 5000; the exact linearisation reaches 0.99)."""
    batch_size: int = field(default=256, metadata=in_range(1))
    """Transitions per gradient step."""
    seed: int = 0
    """Seed of the initialisation and of the batches."""


class SensitivityModel(torch.nn.Module):
    """``g(p)``: for each of ``m`` constraints, the gradient of its next value w.r.t. the action."""

    def __init__(self, dim: int, n_constraints: int, hidden: tuple[int, ...], low: np.ndarray,
                 high: np.ndarray) -> None:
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


class AnalyticSensitivity:
    """The exact first-order model ``g_i(p) = -max_step * grad h_i(p)`` (for ``c_i = -h_i`` and
    ``p' = p + max_step a``, the point embodiment): a drop-in for :class:`SensitivityModel`."""

    def __init__(self, constraint_set: Any, max_step: float) -> None:
        p = ca.SX.sym("p", constraint_set.dim)
        h = ca.vertcat(*[s.casadi(p) for s in constraint_set.shapes])
        self.dim, self.m = constraint_set.dim, len(constraint_set.shapes)
        self._jac = ca.Function("dh", [p], [-float(max_step) * ca.jacobian(h, p)])

    def numpy_forward(self, p: np.ndarray) -> np.ndarray:
        """``g(p)``, shape ``(m, dim)``."""
        return np.asarray(self._jac(np.asarray(p, dtype=float)), dtype=float).reshape(self.m, self.dim)


class SafetyLayer(QPFilter):
    """The safety layer as a :class:`~safectrl.control.filters.SafetyFilter`.

    Args:
        model: the learned sensitivities (:func:`fit_sensitivity`), or :class:`AnalyticSensitivity`.
        constraint_set: the task's constraints; each region's value is measured at the state.
        margin: every region's bound is ``C_i = -margin``.
        solver: qpsolvers back end for several active constraints or a binding box;
            ``"closed_form"`` uses only Dalal's closed form (one active constraint).
        fallback: ``"brake"`` or ``"raise"`` when the correction is infeasible or fails.
        closed_form: try the closed form first (False: always the QP).
        tangent_bias: deadlock remedy: when a constraint binds, ``tangent_bias * |a|`` is added
            along the tangent of the most violated one before the correction. 0 (default) is Dalal's.
    """

    def __init__(self, model: Any, constraint_set: Any, *, margin: float = 0.05, solver: str = "daqp",
                 fallback: str = "brake", closed_form: bool = True, tangent_bias: float = 0.0) -> None:
        if not math.isfinite(margin):
            raise ConfigError(f"margin must be finite, got {margin}")
        super().__init__(model.dim, solver=solver, fallback=fallback, closed_form=closed_form,
                         tangent_bias=tangent_bias)
        self.model, self.cs, self.bound = model, constraint_set, -float(margin)

    def problem(self, a_g: np.ndarray, c: np.ndarray, g: np.ndarray) -> Problem | None:
        """``min ||a - a_g||^2  s.t.  g a <= C - c`` in the box, for measured values ``c`` (m,) and
        sensitivities ``g`` (m, dim); None when ``a_g`` already keeps every bound."""
        slack = self.bound - c
        excess = g @ a_g - slack
        if float(excess.max()) <= 0.0:
            return None
        if self.tangent_bias:
            worst = int(np.argmax(excess / np.maximum(np.linalg.norm(g, axis=1), 1e-12)))  # in distance units
            a_g = self._biased(a_g, g[worst])
        return Problem.projection(a_g, G=g, h=slack, lb=self.lo, ub=self.hi)

    def correct(self, a_g: np.ndarray, c: np.ndarray, g: np.ndarray) -> FilterResult:
        """The correction of ``a_g`` for measured values ``c`` and sensitivities ``g``."""
        t0 = time.perf_counter()
        a_g = self._nominal(a_g)
        return self._result(t0, a_g, float(np.max(c)), self.problem(a_g, np.asarray(c, dtype=float), g))

    def filter(self, obs: np.ndarray, action: np.ndarray) -> FilterResult:
        t0 = time.perf_counter()
        a_g = self._nominal(action)
        p = obs[: self.dim]
        c = np.array([-s.point_distance(p) for s in self.cs.shapes])
        return self._result(t0, a_g, float(c.max()), self.problem(a_g, c, self.model.numpy_forward(p)))
