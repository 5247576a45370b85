"""Safe Experience Reshaping (SER, the paper's Algorithm 1 and section IV-C), with its variants.

Given a pretrained guiding policy ``pi_g`` and the constraint critic ``G`` learned from its
transitions, one loop trains the safe policy ``pi_s`` (SAC):

    for each step t:
        a   = pi_g(s) if the guide acts at t else pi_s(s)      (cfg.behaviour, below)
        a*  = tangent projection of a if G(p) > xi else a      (SERProjection: the reshaping)
        execute a*; store <s, a*, r, s'> and whether a* != a    (the reshaped experience)
        one SAC update of pi_s on a minibatch; with cfg.pull_weight > 0 the actor's loss also
        gets  pull_weight * 1[reshaped] * ||tanh(mu(s)) - a*||^2
        every cfg.eval_every steps: pi_s alone (no filter) on the task, recorded

Who acts (``behaviour``):

- ``"guide"``: Algorithm 1 as written: ``pi_g``'s sampled action, reshaped when risky; ``pi_s``
  learns off-policy from that experience and never acts while training.
- ``"policy"``: section IV-C's reading ("the agent performs its policy network's predictions and
  executes the corrected action"): ``pi_s``'s own sampled action, reshaped. From scratch, the
  first ``sac.learning_starts`` steps are uniform random actions (as SAC), reshaped too.
- ``"schedule"``: at each step the guide acts with probability ``1 - t / schedule_steps``
  (never below 0), ``pi_s`` otherwise: per step, as DAgger's beta-mixing, so every episode
  has ``pi_s`` act on the states the guide leads to.

How ``pi_s`` starts (``init``): ``"scratch"`` (fresh networks) or ``"guide"``: its actor, its
critics and its entropy coefficient are copied from the guide's SAC run when ``guide`` is that
run's :class:`~safectrl.rl.common.TrainResult`; when ``guide`` is only an actor (what
``experiments.catalogue.guiding_policy`` returns today) only the actor is copied and the critics
start fresh (then the first updates move the copied actor by an untrained critic's gradient).

The pulling term (``pull_weight``; 0 is the paper): on reshaped transitions only, the squared
distance between the actor's deterministic action ``tanh(mu(s))`` and the executed safe action,
in the actor's [-1, 1] units, averaged over the minibatch (so it is the expectation over the
buffer of ``1[reshaped] ||mu - a*||^2``). Why the squared distance of the mean and not the
negative log-likelihood of ``a*``: the executed action often lies on the action box (a
projection at full speed), where the tanh-Gaussian's log-density needs ``atanh(+-1)`` and is
unbounded; and the likelihood would also shrink the policy's standard deviation, which SAC's
entropy tuning controls. The mean-squared form is TD3+BC's (Fujimoto and Gu, 2021). Why it is
needed: the critic learns ``Q(s, a*)`` for executed actions only, never for the inward actions
the projection removed, so the actor can keep proposing them (its filtered behaviour looks safe,
its unfiltered actions are not); the term teaches the correction itself.

One seed is a batch of one: :func:`train` runs the seed-batched loop
(:func:`safectrl.rl.batched_ser.train_batched`) for ``cfg.sac.seed`` alone, so a seed's numbers
are the same trained alone or beside others. The settings and the parts of the loop are in
:mod:`safectrl.rl.ser_core` (re-exported here).
"""

from __future__ import annotations

from typing import Any

from safectrl.rl.batched_ser import train_batched
from safectrl.rl.common import Callback, EnvFn, seed_everything
from safectrl.rl.ser_core import (
    BEHAVIOURS, INITS, MODES, VARIANTS, PulledActorOptimizer, SERConfig, SERResult, evaluate_alone, guide_actor,
    make_filter, start_from_guide, twin_env_fn, variant,
)


def train(env_fn: EnvFn, cfg: SERConfig, *, guide: Any, risk: Any, callback: Callback | None = None,
          eval_env_fn: EnvFn | None = None, progress: bool = False) -> SERResult:
    """Train the safe policy on reshaped experience (one loop for every variant).

    Args:
        env_fn: makes the training environment (called once).
        cfg: the configuration (who acts, how ``pi_s`` starts, the pulling term, evaluations).
        guide: the guiding policy: an actor with ``act(obs, deterministic)``, or the guide's
            ``sac.train`` result (then ``init="guide"`` copies its critics and alpha too).
        risk: the critic as a risk function (``value_and_grad``), e.g.
            ``CasadiRisk(to_casadi(critic))``, or ``filters.oracle_risk``.
        callback: called with each finished behaviour episode's record; ``False`` stops training.
        eval_env_fn: the evaluations' environment (default: a fresh copy of the training task's,
            capped at ``cfg.eval_horizon``).
    Records: :data:`~safectrl.rl.common.EPISODE_FIELDS` plus ``alpha``, ``guide_steps`` (steps
    of the episode where the guide acted) and ``seed``.
    """
    seed_everything(cfg.sac.seed)  # python's, numpy's and torch's global streams, as SACConfig.seed says
    one = None if callback is None else (lambda i, record: callback(record))
    (result,) = train_batched([env_fn], cfg, [cfg.sac.seed], guides=[guide], risks=[risk],
                              eval_env_fns=None if eval_env_fn is None else [eval_env_fn], callback=one,
                              progress=progress)
    return result


__all__ = ["BEHAVIOURS", "INITS", "MODES", "PulledActorOptimizer", "SERConfig", "SERResult", "VARIANTS",
           "evaluate_alone", "guide_actor", "make_filter", "start_from_guide", "train", "twin_env_fn", "variant"]
