"""What the method modules share: the settings convention and its check, controllers made from
policies and filters, and actors rebuilt from a run's checkpoint.

A method's settings are a frozen dataclass deriving from :class:`Settings`: every field has a
default and a docstring (unit or range), numeric ranges are ``field(metadata={"range": (lo,
hi)})`` (inclusive, ``None`` for an open end), choices are ``Literal`` types. Building one
checks every field against that (:mod:`safectrl.validation`, the algorithms' configs' validator
too: a :class:`~safectrl.errors.ConfigError` names the class, the field, the value and what was
expected). A setting passed on to an algorithm's or a filter's setting of the same name takes
its default from there (:func:`~safectrl.validation.mirror_field`), so that each default is
written once. A setting whose default depends on the task or the budget is ``None`` by default
and resolved by :meth:`Settings.resolved` at run time; a run records the resolved values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from safectrl.experiments.episodes import Controller, StatefulController, load_state, make_env
from safectrl.validation import Checked, check_fields

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec

@dataclass(frozen=True)
class Settings(Checked):
    """Base of every method's settings: checks its fields when built (:mod:`safectrl.validation`,
    the validator of the algorithms' configs too)."""

    def resolved(self, spec: RunSpec) -> Any:
        """These settings with every task- or budget-dependent default (``None``) made concrete
        for ``spec`` (a RunSpec). The base has none."""
        return self


def replace_none(settings: Any, **values: Any) -> Any:
    """``settings`` with each field named in ``values`` set to that value where it is ``None``."""
    todo = {k: v for k, v in values.items() if getattr(settings, k) is None}
    return dataclasses.replace(settings, **todo) if todo else settings


# ---------------------------------------------------------------------------------------------
# Controllers


def deterministic(policy: Any) -> Any:
    """``obs -> policy.act(obs, deterministic=True)``: a policy's nominal action for a filter."""
    return lambda obs: policy.act(obs, deterministic=True)


def policy_act(policy: Any) -> Controller:
    """A policy's deterministic action as a controller (never an intervention)."""
    return lambda obs: (policy.act(obs, deterministic=True), False)


def filtered_act(nominal: Any, filt: Any) -> Controller:
    """``nominal(obs)`` passed through a safety filter (``filt.filter(obs, a) -> FilterResult``)."""
    def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        result = filt.filter(obs, nominal(obs))
        return result.action, result.intervened

    reset = getattr(filt, "reset", None)  # a filter with per-episode state (the tangent bias's direction)
    return StatefulController(act, reset) if callable(reset) else act


def switched_act(nominal: Any, switch: Any) -> Controller:
    """``nominal(obs)`` through a switch (``switch(obs, a) -> outcome`` with ``.action``, ``.intervened``)."""
    def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        out = switch(obs, nominal(obs))
        return out.action, out.intervened

    return act


# ---------------------------------------------------------------------------------------------
# Actors from a run's checkpoint


def _dims(spec: RunSpec) -> tuple[int, int, np.ndarray, np.ndarray]:
    env = make_env(spec)
    space = env.action_space
    return env.observation_space.shape[0], space.shape[0], space.low.astype(float), space.high.astype(float)


def load_sac_actor(spec: RunSpec, name: str = "actor") -> Any:
    """The squashed-Gaussian actor a SAC-based run saved as ``checkpoint/<name>.pt``."""
    from safectrl.rl.sac_core import SquashedGaussianActor

    obs_dim, act_dim, low, high = _dims(spec)
    actor = SquashedGaussianActor(obs_dim, act_dim, (spec.budget.hidden, spec.budget.hidden), low, high)
    actor.load_state_dict(load_state(spec.store.path / "checkpoint", name))
    return actor.eval()


def load_gaussian_actor(spec: RunSpec, name: str = "actor") -> Any:
    """The Gaussian actor an on-policy run (PPO-Lag, CPO) saved as ``checkpoint/<name>.pt``."""
    from safectrl.rl.ppo import GaussianActor

    obs_dim, act_dim, low, high = _dims(spec)
    actor = GaussianActor(obs_dim, act_dim, (spec.budget.hidden, spec.budget.hidden), low, high)
    actor.load_state_dict(load_state(spec.store.path / "checkpoint", name))
    return actor.eval()


__all__ = ["Settings", "check_fields", "deterministic", "filtered_act", "load_gaussian_actor", "load_sac_actor",
           "policy_act", "replace_none", "switched_act"]
