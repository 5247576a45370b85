"""Comparison runs: budgets and run specs (:mod:`~safectrl.experiments.spec`), the methods'
settings, runners and loaders (:mod:`~safectrl.experiments.methods`) tied together by the
catalogue (:mod:`~safectrl.experiments.catalogue`), the shared stages
(:mod:`~safectrl.experiments.stages`), episodes and rollouts (:mod:`~safectrl.experiments.episodes`),
the single-run function (:mod:`~safectrl.experiments.runner`) and run identity
(:mod:`~safectrl.experiments.run_record`), executors
(:mod:`~safectrl.experiments.executors`) and the result store (:mod:`~safectrl.store.results`)."""

import importlib
from typing import Any

_HOMES = {
    "PROFILE_SEEDS": "experiment", "PROFILES": "experiment", "load_experiment": "experiment",
    "identity": "run_record", "identity_diff": "run_record", "run_one": "runner",
    "Budget": "spec", "RunSpec": "spec", "MethodOutput": "episodes", "PERTURBATION": "episodes",
    "make_env": "episodes", "rollout": "episodes", "spec_from_run": "recorded",
}
"""The package's public names and the module each lives in. They are imported when first asked
for, so that importing one module of the package (``safectrl.experiments.spec``, say) does not
import the others (the catalogue, every method, torch)."""


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'safectrl.experiments' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"safectrl.experiments.{_HOMES[name]}"), name)
    globals()[name] = value
    return value


__all__ = sorted(_HOMES)
