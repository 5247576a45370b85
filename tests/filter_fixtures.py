"""The filters' shared fixtures.

1. The QP fixture problems, one set for every filter and every back end, with a slow reference
for each: the brute-force active-set solution (every set of rows, KKT checked).

Kinds, each the problem one filter builds (the projection of a nominal action, ``P = I``):

- ``tangent``: one equality row (SER, tangent mode), box ``[-1, 1]``;
- ``halfspace``: one inequality row (CBF, SER halfspace mode, the safety layer with one constraint);
- ``several``: two or three inequality rows, feasible by construction (the safety layer);
- ``joint``: one equality row in 7 joint velocities with an uneven box (the joint-space projection);
- ``infeasible``: one inequality row that no point of the box meets (every filter's fallback).

2. The deadlock set-up (:func:`drive_at_the_target`): on circumnavigation the start, the tumour's
centre and the target are on one line, and a nominal controller that heads straight for the
target pushes straight into the tumour.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from safectrl.control.qp import Problem


@dataclass(frozen=True)
class Fixture:
    name: str
    kind: str
    problem: Problem
    reference: np.ndarray | None
    """The optimum by brute force (None: infeasible)."""


def reference_solution(problem: Problem) -> np.ndarray | None:
    """The unique optimum of a projection problem by enumeration: for every set of inequality rows
    (box rows included) taken as active with the equality rows, the point ``x0 - M^T lambda`` with
    ``M x = r``; the one with nonnegative inequality multipliers that meets every constraint."""
    x0, n = problem.nominal, problem.dim
    rows, rhs = [], []
    if problem.G is not None:
        rows += list(problem.G)
        rhs += list(problem.h)
    eye = np.eye(n)
    for i in range(n):
        if problem.ub is not None:
            rows.append(eye[i]), rhs.append(problem.ub[i])
        if problem.lb is not None:
            rows.append(-eye[i]), rhs.append(-problem.lb[i])
    eq_rows = [] if problem.A is None else list(problem.A)
    eq_rhs = [] if problem.b is None else list(problem.b)
    tol = 1e-10
    for size in range(n - len(eq_rows) + 1):
        for active in itertools.combinations(range(len(rows)), size):
            M = np.array(eq_rows + [rows[i] for i in active]).reshape(-1, n)
            r = np.array(eq_rhs + [rhs[i] for i in active])
            if len(M) and np.linalg.matrix_rank(M) < len(M):
                continue
            lam = np.linalg.solve(M @ M.T, M @ x0 - r) if len(M) else np.zeros(0)
            if np.any(lam[len(eq_rows):] < -tol):
                continue
            x = x0 - M.T @ lam
            if problem.violation(x) <= tol:
                return x
    return None


def fixture_problems(seed: int = 0, count: int = 60) -> list[Fixture]:
    """The shared set: ``count`` problems of each kind in 2 and 3 dimensions (joint: 7)."""
    rng = np.random.default_rng(seed)
    out: list[Fixture] = []

    def add(kind: str, problem: Problem) -> None:
        out.append(Fixture(f"{kind}-{problem.dim}d-{len(out)}", kind, problem, reference_solution(problem)))

    for dim in (2, 3):
        lo, hi = -np.ones(dim), np.ones(dim)
        for _ in range(count):
            a, n = rng.uniform(-1, 1, dim), rng.normal(size=dim)
            add("tangent", Problem.projection(a, A=n[None], b=np.zeros(1), lb=lo, ub=hi))
            a, n = rng.uniform(-1, 1, dim), rng.normal(size=dim)
            add("halfspace", Problem.projection(a, G=n[None], h=np.array([rng.uniform(-0.5, 0.5) * np.abs(n).sum()]),
                                                lb=lo, ub=hi))
            m = int(rng.integers(2, 4))
            G, z = rng.normal(size=(m, dim)), rng.uniform(-0.5, 0.5, dim)
            add("several", Problem.projection(rng.uniform(-1, 1, dim), G=G, h=G @ z + rng.uniform(0, 0.3, m),
                                              lb=lo, ub=hi))
        for _ in range(count // 6):
            n = rng.normal(size=dim)
            add("infeasible", Problem.projection(rng.uniform(-1, 1, dim), G=n[None],
                                                 h=np.array([-np.abs(n).sum() - rng.uniform(0.1, 1.0)]), lb=lo, ub=hi))
    for _ in range(count // 2):
        v = rng.uniform(0.2, 2.0, 7)
        add("joint", Problem.projection(rng.uniform(-v, v), A=rng.normal(size=(1, 7)), b=np.zeros(1), lb=-v, ub=v))
    return out


def drive_at_the_target(env, filt, steps: int = 1500, seed: int = 0) -> dict:
    """Run the straight-at-the-target guide (unit action toward the target) through ``filt``."""
    obs, _ = env.reset(seed=seed)
    target = np.asarray(env.task.target.position, dtype=float)
    run = {"violations": 0, "success": False, "min_distance": np.inf, "steps": 0, "path": [obs[: env.dim].copy()]}
    for t in range(steps):
        p = obs[: env.dim]
        result = filt.filter(obs, (target - p) / np.linalg.norm(target - p))
        obs, _, terminated, truncated, info = env.step(result.action)
        run["violations"] += int(info["violation"])
        run["min_distance"] = min(run["min_distance"], info["constraint_distance"])
        run["success"] = run["success"] or bool(info["is_success"])
        run["steps"], run["last_action"] = t + 1, result.action
        run["path"].append(obs[: env.dim].copy())
        if terminated or truncated:
            break
    run["path"] = np.array(run["path"])
    return run
