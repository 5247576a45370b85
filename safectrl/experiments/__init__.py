"""Comparison runs: budgets and run specs (:mod:`~safectrl.experiments.spec`), the methods'
settings, runners and loaders (:mod:`~safectrl.experiments.methods`) tied together by the
catalogue (:mod:`~safectrl.experiments.catalogue`), the shared stages
(:mod:`~safectrl.experiments.stages`), episodes and rollouts (:mod:`~safectrl.experiments.episodes`),
the single-run function (:mod:`~safectrl.experiments.runner`) and run identity
(:mod:`~safectrl.experiments.run_record`), executors
(:mod:`~safectrl.experiments.executors`) and the result store (:mod:`~safectrl.experiments.results`)."""

from safectrl.experiments.experiment import PROFILE_SEEDS, PROFILES, load_experiment
from safectrl.experiments.run_record import identity, identity_diff
from safectrl.experiments.runner import run_one
from safectrl.experiments.spec import PERTURBATION, Budget, MethodOutput, RunSpec, make_env, rollout, spec_from_run

__all__ = ["PERTURBATION", "PROFILE_SEEDS", "PROFILES", "Budget", "MethodOutput", "RunSpec", "identity",
           "identity_diff", "load_experiment", "make_env", "rollout", "run_one", "spec_from_run"]
