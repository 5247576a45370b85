"""Methods of your own, in a few lines: a safety filter over the shared guiding policy
(:func:`filter_method`), a controller (:func:`controller_method`) or a learner
(:func:`learner_method`), each made into a :class:`~safectrl.experiments.catalogue.Method`, the
contract the built-in methods meet. The toolkit does the rest as for them: training and
evaluation episodes, metrics and stalls, the perturbed evaluation, the run's record and resume,
``safectrl evaluate``, the report's rows, figures and statistics against SER.

A method is named from outside the package, by its import path, never registered::

    # my_pkg/filters.py
    from dataclasses import dataclass, field

    import numpy as np

    from safectrl import tasks
    from safectrl.experiments.custom import filter_method
    from safectrl.experiments.methods.base import Settings


    @dataclass(frozen=True)
    class SlideSettings(Settings):
        distance: float = field(default=0.05, metadata={"range": (0.0, 1.0)})
        \"\"\"Within this distance of a constraint (task units) the step towards it is removed.\"\"\"


    def make_slide(spec, settings):
        task = tasks.load(spec.task)
        constraints, dim = task.constraint_set(), task.dim
        steps = 1e-4 * np.eye(dim)

        def slide(obs, action):  # the action is the tool tip's velocity, in [-1, 1] per axis
            p = obs[:dim]
            if constraints.point_distance(p) >= settings.distance:
                return action, False
            normal = np.array([constraints.point_distance(p + h) - constraints.point_distance(p - h)
                               for h in steps])
            normal /= np.linalg.norm(normal) + 1e-12  # away from the constraint
            inward = min(0.0, float(action @ normal))
            return action - inward * normal, inward < 0.0

        return slide


    METHOD = filter_method("slide", make_slide, settings=SlideSettings)

and in the experiment file::

    [methods.slide]
    from = "my_pkg.filters:METHOD"
    distance = 0.08

The folder that holds ``my_pkg`` must be importable wherever the runs run (``PYTHONPATH``, or the
package installed; for Ray, the cluster's ``runtime_env``: see the tutorial).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.experiments.catalogue import CostModel, Method, check_method
from safectrl.experiments.episodes import (
    Controller, Controllers, EpisodeMetrics, MethodOutput, StatefulController, load_state, make_env,
)
from safectrl.experiments.guide_stage import guiding_policy
from safectrl.experiments.methods.base import Settings, deterministic, policy_act
from safectrl.experiments.methods.controllers import controller_output

POLICY = "policy"
"""The name a learner's policy is checkpointed under (``checkpoint/policy.pt``, weights only)."""


@dataclass(frozen=True)
class NoSettings(Settings):
    """The settings of a method that has none: its runs record ``settings = {}``."""


def filter_method(name: str, make_filter: Callable[[Any, Any], Any], *, settings: type = NoSettings,
                  description: str = "", stages: tuple[str, ...] = ("guide",), cost: CostModel | None = None,
                  label: str = "", colour: str = "") -> Method:
    """A safety filter over the shared guiding policy, as a :class:`Method` (a controller: it does
    not learn), built the way the CBF is built.

    ``make_filter(spec, settings)`` is called once per run (and once per rebuild, for
    ``evaluate``) with the :class:`~safectrl.experiments.spec.RunSpec` and its resolved settings
    (an instance of ``settings``, a frozen dataclass deriving from
    :class:`~safectrl.experiments.methods.base.Settings`); it returns the filter:
    ``filter(obs, action) -> (action, intervened)``, where ``action`` is the guiding policy's
    deterministic action for ``obs`` and the result is the action executed (or a safectrl
    :class:`~safectrl.control.filters.SafetyFilter`, whose ``filter`` gives a ``FilterResult``). A
    filter with per-episode state has ``reset()``, called at each episode's start. ``stages``:
    the shared stages it stands on, the guide always (``"critic"`` too if it reads
    :func:`~safectrl.experiments.critic_stage.shared_critic`). ``cost``: its estimate (default:
    :data:`~safectrl.experiments.catalogue.CONTROLLER_COST`)."""
    stages = tuple(dict.fromkeys(("guide", *stages)))

    def build(spec: Any) -> Controller:
        made = make_filter(spec, spec.resolved_settings)
        call = made.filter if callable(getattr(made, "filter", None)) else made
        if not callable(call):
            raise ConfigError(f"method {name!r}: make_filter gave a {type(made).__name__}, not a filter "
                              "filter(obs, action) -> (action, intervened)")
        nominal = deterministic(guiding_policy(spec))

        def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
            return _action_and_flag(call(obs, nominal(obs)), name)

        reset = getattr(made, "reset", None)
        return StatefulController(act, reset) if callable(reset) else act

    return _checked(Method(name, description or f"{name}: a safety filter of your own over the guiding policy",
                           settings, lambda spec: controller_output(spec, build(spec)),
                           lambda spec: Controllers(build(spec)), stages, False, cost, label=label, colour=colour))


def controller_method(name: str, make_controller: Callable[[Any, Any], Any], *, settings: type = NoSettings,
                      description: str = "", stages: tuple[str, ...] = (), cost: CostModel | None = None,
                      label: str = "", colour: str = "") -> Method:
    """A controller, as a :class:`Method` (it does not learn: its training phase is
    ``budget.controller_episodes`` episodes, like the MPC's).

    ``make_controller(spec, settings)`` returns ``act(obs) -> action`` (or an object with
    ``act(obs)``; with ``reset()`` it is called at each episode's start), built once per run and
    once per rebuild; its actions are never counted as interventions. ``stages``: the shared
    stages it reads (none by default; :func:`~safectrl.experiments.guide_stage.guiding_policy`
    needs ``"guide"``)."""

    def build(spec: Any) -> Controller:
        made = make_controller(spec, spec.resolved_settings)
        call = made.act if callable(getattr(made, "act", None)) else made
        if not callable(call):
            raise ConfigError(f"method {name!r}: make_controller gave a {type(made).__name__}, not a controller "
                              "act(obs) -> action")

        def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
            return np.asarray(call(obs), dtype=float), False

        reset = getattr(made, "reset", None)
        return StatefulController(act, reset) if callable(reset) else act

    return _checked(Method(name, description or f"{name}: a controller of your own", settings,
                           lambda spec: controller_output(spec, build(spec)), lambda spec: Controllers(build(spec)),
                           tuple(stages), False, cost, label=label, colour=colour))


# ---------------------------------------------------------------------------------------------
# Learners


@dataclass(frozen=True)
class LearnerConfig:
    """What a learner of the user's own is given besides its environment (``train(env_fn, cfg)``):
    the run's seed and step budget and the network width every learner of the comparison shares,
    and its own settings."""

    seed: int
    """The run's seed (python's, numpy's and torch's generators are seeded with it already)."""
    total_steps: int
    """Its environment steps (``budget.train_steps``)."""
    hidden_sizes: tuple[int, ...]
    """Its networks' hidden layers (``budget.hidden``, two layers), the width of every learner."""
    settings: Any
    """Its own settings, resolved: an instance of its settings class."""


def default_policy(env: Any, cfg: LearnerConfig) -> Any:
    """The network a learner's policy is rebuilt into when it names none: safectrl's SAC actor
    (:class:`~safectrl.rl.sac_core.SquashedGaussianActor`) of ``cfg.hidden_sizes``, sized from
    ``env``'s spaces, as :func:`safectrl.rl.sac.train` makes it."""
    from safectrl.rl.sac_core import SquashedGaussianActor

    space = env.action_space
    return SquashedGaussianActor(env.observation_space.shape[0], space.shape[0], tuple(cfg.hidden_sizes),
                                 space.low.astype(float), space.high.astype(float))


def learner_method(name: str, train: Callable[[Any, LearnerConfig], Any], *, settings: type = NoSettings,
                   make_policy: Callable[[Any, LearnerConfig], Any] = default_policy, description: str = "",
                   stages: tuple[str, ...] = (), cost: CostModel | None = None, label: str = "",
                   colour: str = "") -> Method:
    """A learner, as a :class:`Method`, its loop written as the built-ins' are:
    ``train(env_fn, cfg) -> TrainResult``.

    ``env_fn()`` gives the run's training environment (the same one each call, wrapped so that
    its episodes' minimum distance and stalls are recorded; ``budget.train_horizon`` caps them);
    ``cfg`` is a :class:`LearnerConfig`. It returns a :class:`safectrl.rl.common.TrainResult`:
    ``policy`` (a torch module with ``act(obs, deterministic=True) -> action``: the final
    controller, evaluated without noise), ``records`` (one per finished training episode, in
    order, with the keys of :data:`safectrl.rl.common.EPISODE_FIELDS`) and ``wall_time``.

    The policy's weights are checkpointed (``checkpoint/policy.pt``, weights only, no pickle) and
    loaded for ``evaluate`` into ``make_policy(env, cfg)``, a new network of the same shape
    (default: :func:`default_policy`, the SAC actor); a run whose policy does not fit it fails,
    saying so, before it is sealed. ``cost``: its estimate (default:
    :data:`~safectrl.experiments.catalogue.LEARNER_COST`)."""

    def config(spec: Any) -> LearnerConfig:
        b = spec.budget
        return LearnerConfig(int(spec.seed), int(b.train_steps), (b.hidden, b.hidden), spec.resolved_settings)

    def run(spec: Any) -> MethodOutput:
        cfg = config(spec)
        metrics = EpisodeMetrics(make_env(spec, training=True))
        result = train(lambda: metrics, cfg)
        policy = _fitting_policy(result, make_policy(metrics, cfg), name)
        return MethodOutput(metrics.attach(list(result.records)), policy_act(policy),
                            summary={"train_seconds": float(result.wall_time)}, modules={POLICY: policy})

    def load(spec: Any) -> Controllers:
        net = make_policy(make_env(spec), config(spec))
        net.load_state_dict(load_state(spec.store.path / "checkpoint", POLICY))
        return Controllers(policy_act(net.eval()))

    return _checked(Method(name, description or f"{name}: a learner of your own", settings, run, load, tuple(stages),
                           True, cost, label=label, colour=colour))


def _fitting_policy(result: Any, rebuilt: Any, name: str) -> Any:
    """``result.policy``, once it is a torch module whose weights fit ``rebuilt`` (the network
    ``evaluate`` loads them into): a SafeCtrlError otherwise, which fails the run with the fix."""
    import torch

    policy = getattr(result, "policy", None)
    if not all(hasattr(result, k) for k in ("records", "wall_time")) or not isinstance(policy, torch.nn.Module):
        raise SafeCtrlError(f"method {name!r}: train returned a {type(result).__name__}, not a "
                            "safectrl.rl.common.TrainResult with a torch policy, its episode records and wall_time")
    if not callable(getattr(policy, "act", None)):
        raise SafeCtrlError(f"method {name!r}: its policy {type(policy).__name__} has no act(obs, deterministic=True)")
    have = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    want = {k: tuple(v.shape) for k, v in rebuilt.state_dict().items()}
    if have != want:
        differ = sorted(set(have) ^ set(want)) or sorted(k for k in have if have[k] != want[k])
        raise SafeCtrlError(f"method {name!r}: its policy ({type(policy).__name__}) does not fit the network "
                            f"make_policy builds ({type(rebuilt).__name__}; they differ in {', '.join(differ[:4])}); "
                            "give learner_method(..., make_policy=...) that builds the policy's network, so that "
                            "evaluate can load its weights")
    return policy


# ---------------------------------------------------------------------------------------------
# Shared


def _action_and_flag(out: Any, name: str) -> tuple[np.ndarray, bool]:
    """A filter's result as ``(action, intervened)``: a pair, or an object with ``.action`` and
    ``.intervened`` (a safectrl ``FilterResult``)."""
    if hasattr(out, "action") and hasattr(out, "intervened"):
        return np.asarray(out.action, dtype=float), bool(out.intervened)
    try:
        action, intervened = out
    except (TypeError, ValueError):
        raise SafeCtrlError(f"method {name!r}: its filter returned {type(out).__name__}, not (action, "
                            "intervened)") from None
    return np.asarray(action, dtype=float), bool(intervened)


def _checked(entry: Method) -> Method:
    check_method(entry)  # a mistake is an error where the method is made, in the user's own module
    return entry


__all__ = ["LearnerConfig", "NoSettings", "POLICY", "controller_method", "default_policy", "filter_method",
           "learner_method"]
