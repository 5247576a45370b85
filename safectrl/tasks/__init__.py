"""Tasks: the strict TOML task format (:mod:`~safectrl.tasks.spec`), the analytic constraint
geometry in numpy and CasADi (:mod:`~safectrl.tasks.geometry`) and drawing it
(:mod:`~safectrl.tasks.plotting`). ``from safectrl import tasks; tasks.load("navigation")``."""

from safectrl.tasks.spec import (
    EMBODIMENTS, ConstraintSpec, Dynamics, EmbodimentMap, Episode, Grasp, Reward, Start, Target, TaskSpec, Workspace,
    builtin_names, from_dict, load, resolve,
)

__all__ = ["EMBODIMENTS", "ConstraintSpec", "Dynamics", "EmbodimentMap", "Episode", "Grasp", "Reward", "Start", "Target",
           "TaskSpec", "Workspace", "builtin_names", "from_dict", "load", "resolve"]
