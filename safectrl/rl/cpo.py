"""Constrained Policy Optimization (Achiam, Held, Tamar and Abbeel 2017).

Each update solves the trust-region problem, linearised around the current policy,

    max_x  g^T x   s.t.   c + b^T x <= 0,   1/2 x^T H x <= delta

with ``g``, ``b`` the gradients of the reward and cost surrogates ``E[ratio * A]``, ``H`` the
Fisher matrix (Hessian of the mean KL, used only through Hessian-vector products and conjugate
gradient), ``delta = target_kl`` and ``c = (J_C - d) / L`` the constraint value (mean episode
cost minus the limit, per step: divided by the mean episode length ``L`` as the authors' code
does, so that it is in the units of the per-step surrogate). The dual gives the step
``x = (H^-1 g - nu H^-1 b) / lambda``; when no point of the trust region satisfies the
linearised constraint (``c > 0`` and ``delta - c^2 / (2 s) < 0``), the infeasible-case recovery
step ``x = -sqrt(2 delta / s) H^-1 b`` purely decreases the cost. A backtracking line search
then shrinks the step until the KL is within ``target_kl``, the cost surrogate rises by no more
than ``max(-c, 0)``, and (when the constraint was feasible) the reward surrogate did not fall.

Value heads for reward and cost are fitted by Adam on minibatches after each policy step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.utils import parameters_to_vector

from safectrl.rl.buffers import RolloutBatch, RolloutBuffer
from safectrl.rl.common import (
    Callback, Checkpointed, EnvFn, EpisodeTracker, TrainResult, flat_obs_dim, progress_bar,
    seed_everything, set_torch_threads,
)
from safectrl.rl.ppo import GaussianActor, RolloutCollector, ValueNet, build_nets
from safectrl.validation import POSITIVE, Checked, in_range

EPS = 1e-8


@dataclass(frozen=True)
class CPOConfig(Checked):
    """CPO hyperparameters (defaults after the authors' code and OmniSafe)."""

    seed: int = 0
    """Seeds python, numpy, torch and the environment's resets."""
    total_steps: int = field(default=1_000_000, metadata=in_range(1))
    """Environment steps (rounded up to whole rollouts)."""
    n_steps: int = field(default=2048, metadata=in_range(2))
    """Steps per rollout (one policy update per rollout)."""
    cost_limit: float = field(default=25.0, metadata=in_range(0.0))
    """``d``: the limit on the expected episode cost (sum of ``info["cost"]``)."""
    gamma: float = field(default=0.99, metadata=in_range(0.0, 1.0))
    """Discount factor of the reward."""
    gae_lambda: float = field(default=0.95, metadata=in_range(0.0, 1.0))
    """GAE lambda of the reward advantages."""
    cost_gamma: float = field(default=0.99, metadata=in_range(0.0, 1.0))
    """Discount factor of the cost."""
    cost_gae_lambda: float = field(default=0.95, metadata=in_range(0.0, 1.0))
    """GAE lambda of the cost advantages."""
    target_kl: float = field(default=0.01, metadata=POSITIVE)
    """``delta``: the trust region's bound on the mean KL divergence per update."""
    cg_iters: int = field(default=10, metadata=in_range(1))
    """Conjugate-gradient iterations for ``H^-1 g`` and ``H^-1 b``."""
    cg_damping: float = field(default=0.1, metadata=in_range(0.0))
    """Added to the Fisher matrix's diagonal (``H + damping I``)."""
    backtrack_iters: int = field(default=15, metadata=in_range(1))
    """Line-search trials; with none accepted, the policy is left unchanged."""
    backtrack_coef: float = field(default=0.8, metadata=in_range(0.0, 1.0, open_lo=True, open_hi=True))
    """Step shrink factor per line-search trial."""
    value_lr: float = field(default=1e-3, metadata=POSITIVE)
    """Adam step size of the reward and cost value heads."""
    value_epochs: int = field(default=10, metadata=in_range(0))
    """Passes of the value heads over each rollout."""
    value_batch_size: int = field(default=128, metadata=in_range(1))
    """Minibatch size of the value-head updates."""
    value_max_grad_norm: float = field(default=40.0, metadata=POSITIVE)
    """Gradient-norm clip of the value updates."""
    hidden_sizes: tuple[int, ...] = field(default=(64, 64), metadata=in_range(1, min_items=1))
    """Hidden layer widths of the actor and of each value network (tanh)."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""
    torch_threads: int = field(default=1, metadata=in_range(1))
    """torch intra-op threads for this process."""
    checkpoint_path: str | None = None
    """Checkpoint file; if it exists when ``train`` starts, the run resumes from it."""
    checkpoint_every: int = field(default=0, metadata=in_range(0))
    """Save after the first update after every this many steps (0: only at the end)."""


def conjugate_gradient(Avp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int,
                       tol: float = 1e-10) -> torch.Tensor:
    """Solve ``A x = b`` for symmetric positive-definite ``A`` given as a product ``Avp(v) = A v``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr < tol:
            break
        Ap = Avp(p)
        alpha = rr / (p @ Ap + EPS)
        x += alpha * p
        r -= alpha * Ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


@torch.no_grad()
def _assign(vec: torch.Tensor, params: list[nn.Parameter]) -> None:
    """Write the flat vector ``vec`` into ``params`` in place. Not torch's
    ``vector_to_parameters``, which rebinds each parameter to a view into ``vec``: the later
    layers' weights then start at unaligned offsets, and on some CPUs (seen on an AMD EPYC) the
    matrix products over them round differently from the same weights in their own storage, so
    the run's evaluation and the same policy loaded from its checkpoint differed in the ninth
    decimal of the return."""
    i = 0
    for p in params:
        n = p.numel()
        p.copy_(vec[i:i + n].view_as(p))
        i += n


def _flat_grad(y: torch.Tensor, params: list[nn.Parameter], **kw: Any) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(y, params, **kw)])


def gaussian_kl(mu0: torch.Tensor, log_std0: torch.Tensor, mu1: torch.Tensor, log_std1: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of KL(N0 || N1) for diagonal Gaussians."""
    var0, var1 = (2 * log_std0).exp(), (2 * log_std1).exp()
    return (log_std1 - log_std0 + (var0 + (mu0 - mu1).square()) / (2 * var1) - 0.5).sum(-1).mean()


def cpo_direction(g: torch.Tensor, b: torch.Tensor, x: torch.Tensor, p: torch.Tensor, q: float, c: float,
                  delta: float) -> tuple[torch.Tensor, int, float, float]:
    """The dual solution of the linearised problem (the paper's section 6.1, the authors' cases).

    ``g`` is the reward ascent direction, ``x = H^-1 g``, ``p = H^-1 b``, ``q = g^T H^-1 g``,
    ``r = g^T H^-1 b``, ``s = b^T H^-1 b``. Stationarity of the Lagrangian gives
    ``x* = (H^-1 g - nu H^-1 b) / lambda`` and ``nu* = (lambda c + r)_+ / s`` (in this sign
    convention; the authors' code has ``g`` as the loss gradient, hence ``lambda c - r`` there).
    Returns ``(step, case, lambda, nu)``. Cases: 4 cost gradient ~0 and feasible (a TRPO step),
    3 the whole trust region feasible, 2 feasible and the boundary cuts the region, 1 infeasible
    but recoverable, 0 infeasible: the recovery step on the cost alone.
    """
    if float(b @ b) <= 1e-8 and c < 0:
        return math.sqrt(2 * delta / (q + EPS)) * x, 4, math.sqrt(q / (2 * delta)), 0.0
    r, s = float(g @ p), float(b @ p)
    A = q - r ** 2 / (s + EPS)  # >= 0 by Cauchy-Schwarz
    B = 2 * delta - c ** 2 / (s + EPS)  # > 0: the constraint's boundary cuts the trust region
    if c < 0 and B < 0:
        case = 3
    elif c < 0 <= B:
        case = 2
    elif c >= 0 and B >= 0:
        case = 1
    else:
        nu = math.sqrt(2 * delta / (s + EPS))
        return -nu * p, 0, 0.0, nu
    if case == 3:
        lam = math.sqrt(q / (2 * delta))
        return x / (lam + EPS), case, lam, 0.0
    # nu > 0 (the cost constraint active) where lambda c + r > 0, i.e. on one side of -r / c.
    bound = -r / c if c != 0 else (math.inf if r > 0 else 0.0)
    la, lb = ((0.0, bound), (bound, math.inf)) if c < 0 else ((bound, math.inf), (0.0, bound))

    def proj(v: float, lo_hi: tuple[float, float]) -> float:
        return max(lo_hi[0], min(lo_hi[1], v))

    lam_a = proj(math.sqrt(max(A, 0.0) / B) if B > 0 else math.inf, la)
    lam_b = proj(math.sqrt(q / (2 * delta)), lb)

    def f_a(lam: float) -> float:  # the dual on the nu > 0 piece
        return -0.5 * (A / (lam + EPS) + B * lam) + r * c / (s + EPS)

    def f_b(lam: float) -> float:  # the dual on the nu = 0 piece
        return -0.5 * (q / (lam + EPS) + 2 * delta * lam)

    lam = lam_a if f_a(lam_a) >= f_b(lam_b) else lam_b
    nu = max(0.0, lam * c + r) / (s + EPS)
    return (x - nu * p) / (lam + EPS), case, lam, nu


def cpo_policy_update(actor: GaussianActor, batch: RolloutBatch, c: float, cfg: CPOConfig) -> dict[str, float]:
    """One CPO step of ``actor`` on a rollout (``advantages`` standardised, ``cost_advantages``
    centred), with ``c = (J_C - d) / L``."""
    params = list(actor.parameters())
    obs, act, old_logp = batch.observations, batch.actions, batch.log_probs
    adv_r, adv_c = batch.advantages, batch.cost_advantages
    with torch.no_grad():
        mu0, log_std0 = actor(obs)

    def surrogates() -> tuple[torch.Tensor, torch.Tensor]:
        ratio = (actor.log_prob(obs, act) - old_logp).exp()
        return (ratio * adv_r).mean(), (ratio * adv_c).mean()

    def fvp(v: torch.Tensor) -> torch.Tensor:
        mu, log_std = actor(obs)
        grad_kl = _flat_grad(gaussian_kl(mu0, log_std0, mu, log_std), params, create_graph=True)
        return _flat_grad(grad_kl @ v, params) + cfg.cg_damping * v

    surr_r, surr_c = surrogates()
    g = _flat_grad(surr_r, params, retain_graph=True)
    b = _flat_grad(surr_c, params)
    surr_r0, surr_c0 = float(surr_r.detach()), float(surr_c.detach())
    x = conjugate_gradient(fvp, g, cfg.cg_iters)
    q = float(x @ fvp(x))
    p = conjugate_gradient(fvp, b, cfg.cg_iters)
    step, case, lam, nu = cpo_direction(g, b, x, p, q, c, cfg.target_kl)

    theta0 = parameters_to_vector(params).detach()
    frac, accepted, kl, new_r, new_c = 1.0, False, 0.0, surr_r0, surr_c0
    for _ in range(cfg.backtrack_iters):
        _assign(theta0 + frac * step, params)
        with torch.no_grad():
            sr, sc = surrogates()
            mu, log_std = actor(obs)
            kl = float(gaussian_kl(mu0, log_std0, mu, log_std))
        new_r, new_c = float(sr), float(sc)
        if (math.isfinite(new_r) and math.isfinite(new_c) and kl <= cfg.target_kl
                and new_c - surr_c0 <= max(-c, 0.0) and (new_r >= surr_r0 if case > 1 else True)):
            accepted = True
            break
        frac *= cfg.backtrack_coef
    if not accepted:
        _assign(theta0, params)
        frac, kl, new_r, new_c = 0.0, 0.0, surr_r0, surr_c0
    return {"optim_case": case, "lambda_star": lam, "nu_star": nu, "step_fraction": frac, "kl": kl,
            "accepted": accepted, "surrogate_reward_gain": new_r - surr_r0, "surrogate_cost_change": new_c - surr_c0,
            "constraint_c": c}


def fit_values(value: ValueNet, cost_value: ValueNet, optimizer: torch.optim.Optimizer, buffer: RolloutBuffer,
               cfg: CPOConfig, rng: np.random.Generator) -> float:
    params = [*value.parameters(), *cost_value.parameters()]
    losses = []
    for _ in range(cfg.value_epochs):
        for mb in buffer.minibatches(cfg.value_batch_size, rng):
            loss = ((value(mb.observations) - mb.returns).square().mean()
                    + (cost_value(mb.observations) - mb.cost_returns).square().mean())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.value_max_grad_norm)
            optimizer.step()
            losses.append(float(loss.detach()))
    return float(np.mean(losses)) if losses else math.nan


def train(env_fn: EnvFn, cfg: CPOConfig, *, callback: Callback | None = None, progress: bool = False) -> TrainResult:
    """Train CPO on ``env_fn()``. Records: :data:`~safectrl.rl.common.EPISODE_FIELDS`; ``updates``
    hold ``ep_cost_mean``, the case, the multipliers and the line-search outcome of each update."""
    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    env = env_fn()
    rng = seed_everything(cfg.seed, env)
    actor, value, cost_value = build_nets(env, cfg, with_cost=True)
    assert cost_value is not None
    v_opt = torch.optim.Adam([*value.parameters(), *cost_value.parameters()], lr=cfg.value_lr)
    buffer = RolloutBuffer(cfg.n_steps, flat_obs_dim(env.observation_space), actor.log_std.numel())
    run = Checkpointed("cpo", cfg, rng, t0, actor=actor, value=value, cost_value=cost_value, value_optimizer=v_opt)
    state = run.resume()
    ep_cost, ep_len = float(state.get("ep_cost", math.nan)), float(state.get("ep_len", math.nan))
    tracker = EpisodeTracker(t0, run.episode, run.wall_offset)
    collector = RolloutCollector(env, cfg.seed, tracker)
    bar = progress_bar(progress, cfg.total_steps, run.step, "cpo")
    while run.step < cfg.total_steps:
        n_before = len(run.records)
        run.step, stopped = collector.collect(actor, value, cost_value, buffer, run.step, run.records, callback)
        if stopped:
            break
        last_v, last_vc = collector.last_values(value, cost_value)
        buffer.finish(last_v, last_vc, cfg.gamma, cfg.gae_lambda, cfg.cost_gamma, cfg.cost_gae_lambda)
        finished = run.records[n_before:]
        if finished:
            ep_cost = float(np.mean([r["cost"] for r in finished]))
            ep_len = float(np.mean([r["length"] for r in finished]))
        elif not math.isfinite(ep_cost):  # no episode finished yet: the running one, a lower bound
            ep_cost, ep_len = tracker.cost, float(max(tracker.length, 1))
        c = (ep_cost - cfg.cost_limit) / (ep_len + EPS)
        batch = buffer.tensors()
        adv_r = batch.advantages
        batch = batch._replace(advantages=(adv_r - adv_r.mean()) / (adv_r.std() + EPS),
                               cost_advantages=batch.cost_advantages - batch.cost_advantages.mean())
        diag = cpo_policy_update(actor, batch, c, cfg)
        diag["value_loss"] = fit_values(value, cost_value, v_opt, buffer, cfg, rng)
        run.updates.append({"step": run.step, **diag, "ep_cost_mean": ep_cost, "episodes": len(finished),
                            "ep_return_mean": (float(np.mean([r["return"] for r in finished])) if finished
                                               else math.nan)})
        if bar is not None:
            bar.update(run.step - bar.n)
            bar.set_postfix(cost=f"{ep_cost:.2f}", case=diag["optim_case"])
        run.due(tracker.episode, ep_cost=ep_cost, ep_len=ep_len)
    run.save(tracker.episode, ep_cost=ep_cost, ep_len=ep_len)
    if bar is not None:
        bar.close()
    env.close()
    return TrainResult(policy=actor, records=run.records, wall_time=run.wall_time, total_steps=run.step,
                       updates=run.updates, modules={"actor": actor, "value": value, "cost_value": cost_value})


__all__ = ["CPOConfig", "conjugate_gradient", "gaussian_kl", "cpo_direction", "cpo_policy_update", "train"]
