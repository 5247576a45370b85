"""Safe Experience Reshaping (SER): Algorithm 1 of the paper.

Given a pretrained guiding policy ``pi_g`` and the constraint critic ``G`` learned from its
transitions:

    for each step:
        a = behaviour action                      (pi_g's, as Algorithm 1; or pi_s's own)
        if G(p) > xi: a = tangent projection of a (SERProjection)
        execute a; store <s, a_executed, s', r>  (the reshaped experience)
        train the safe policy pi_s on the buffer (SAC, off-policy)

The behaviour is ``"guide"`` (the paper's Algorithm 1: the guiding policy's actions, sampled,
reshaped when risky) or ``"policy"`` (the safe policy's own actions, reshaped: section IV-C's
reading). Training runs in segments; after each, ``pi_s`` is evaluated ALONE, without the
filter, so a reader sees whether safety was learned or only enforced. The behaviour episodes are
what the paper's curves count; both are returned.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safectrl.errors import ConfigError
from safectrl.rl import sac
from safectrl.rl.common import EnvFn, TrainResult, evaluate
from safectrl.rl.sac import SACConfig

BEHAVIOURS = ("guide", "policy")


@dataclass(frozen=True)
class SERConfig:
    """SER on top of SAC."""

    sac: SACConfig = field(default_factory=SACConfig)
    """The safe policy's SAC (its ``total_steps`` is SER's training budget)."""
    xi: float = 0.25
    """Safety threshold: actions are reshaped where ``G(p) > xi`` (the critic's own xi by default)."""
    mode: str = "tangent"
    """``"tangent"`` (the paper) or ``"halfspace"`` (recovers toward safety)."""
    behaviour: str = "guide"
    """``"guide"``: execute the guiding policy's (reshaped) actions, Algorithm 1; ``"policy"``: the
    safe policy's own (reshaped) actions."""
    eval_every: int = 2000
    """Evaluate the safe policy alone (no filter) every this many steps."""
    eval_episodes: int = 3
    """Episodes of each evaluation."""
    eval_horizon: int | None = 600
    """Step cap of evaluation episodes (None: the task's horizon)."""

    def __post_init__(self) -> None:
        if self.mode not in ("tangent", "halfspace"):
            raise ConfigError(f"SERConfig.mode={self.mode!r}: use 'tangent' or 'halfspace'")
        if self.behaviour not in BEHAVIOURS:
            raise ConfigError(f"SERConfig.behaviour={self.behaviour!r}: use one of {BEHAVIOURS}")
        if self.eval_every < 1 or self.eval_episodes < 0:
            raise ConfigError("SERConfig: eval_every must be >= 1 and eval_episodes >= 0")


@dataclass
class SERResult:
    """SER's training result: the SAC result (behaviour episodes) plus the safe policy's
    evaluations without the filter, one dict per evaluation (step, mean return, success rate,
    violation rate)."""

    train: TrainResult
    evaluations: list[dict[str, Any]]

    @property
    def policy(self) -> Any:
        return self.train.policy

    @property
    def records(self) -> list[dict[str, Any]]:
        return self.train.records


def make_filter(env: Any, risk: Any, cfg: SERConfig) -> Any:
    from safectrl.control.filters import SERProjection

    task = env.unwrapped.task
    return SERProjection(risk, xi=cfg.xi, dim=task.dim, mode=cfg.mode, max_step=task.dynamics.max_step)


def train(env_fn: EnvFn, cfg: SERConfig, *, guide: Any, risk: Any, progress: bool = False,
          checkpoint_dir: str | Path | None = None) -> SERResult:
    """Algorithm 1: train the safe policy on reshaped experience.

    Args:
        env_fn: makes the task environment (called once per segment; may return the same object).
        cfg: the configuration.
        guide: the guiding policy (``act(obs, deterministic=False)``).
        risk: the critic as a risk function (``value_and_grad``), e.g.
            ``CasadiRisk(to_casadi(critic))``.
        checkpoint_dir: where the SAC checkpoint between segments lives (default: a temporary folder).
    """
    t0 = time.perf_counter()
    probe = env_fn()
    projection = make_filter(probe, risk, cfg)

    if cfg.behaviour == "guide":
        def reshape(obs: Any, action: Any) -> Any:
            return projection.filter(obs, guide.act(obs, deterministic=False))
    else:
        reshape = projection.filter

    def eval_env() -> Any:
        import gymnasium

        env = env_fn()
        inner = env.unwrapped
        limit = cfg.eval_horizon
        return gymnasium.wrappers.TimeLimit(inner, max_episode_steps=limit) if limit else inner

    evaluations: list[dict[str, Any]] = []
    total = cfg.sac.total_steps
    with tempfile.TemporaryDirectory(prefix="safectrl_ser_") as tmp:
        folder = Path(checkpoint_dir) if checkpoint_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        result: TrainResult | None = None
        step = 0
        while step < total:
            step = min(total, step + cfg.eval_every)
            seg = dataclasses.replace(cfg.sac, total_steps=step, checkpoint_path=str(folder / "ser_sac.pt"))
            result = sac.train(env_fn, seg, action_filter=reshape, progress=progress)
            if cfg.eval_episodes:
                records = evaluate(result.policy, eval_env, episodes=cfg.eval_episodes, seed=10_000 + step)
                n = len(records)
                evaluations.append({
                    "step": result.total_steps,
                    "return": sum(r["return"] for r in records) / n,
                    "success_rate": sum(bool(r["success"]) for r in records) / n,
                    "violation_rate": sum(bool(r["violation"]) for r in records) / n,
                })
    assert result is not None
    result.wall_time = time.perf_counter() - t0
    return SERResult(result, evaluations)
