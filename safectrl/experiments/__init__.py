"""Comparison runs: budgets and run specs (:mod:`~safectrl.experiments.spec`), the method
catalogue and shared stages (:mod:`~safectrl.experiments.catalogue`), the single-run function
(:mod:`~safectrl.experiments.runner`), executors (:mod:`~safectrl.experiments.executors`) and the
result store (:mod:`~safectrl.experiments.results`)."""

from safectrl.experiments.runner import run_one
from safectrl.experiments.spec import (
    PERTURBATION, PROFILE_SEEDS, PROFILES, Budget, MethodOutput, RunSpec, make_env, rollout, spec_from_run,
)

__all__ = ["PERTURBATION", "PROFILE_SEEDS", "PROFILES", "Budget", "MethodOutput", "RunSpec", "make_env", "rollout",
           "run_one", "spec_from_run"]
