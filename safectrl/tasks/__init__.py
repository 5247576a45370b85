"""Tasks: the task dataclasses (:mod:`~safectrl.tasks.spec`), loaded strictly from TOML
(:mod:`~safectrl.tasks.loading`, with the checks of a task as a whole in
:mod:`~safectrl.tasks.checks`), the analytic constraint geometry in numpy and CasADi
(:mod:`~safectrl.tasks.geometry`) and drawing it (:mod:`~safectrl.tasks.plotting`).
``from safectrl import tasks; tasks.load("navigation")``."""

from safectrl.tasks.loading import builtin_names, from_dict, load, resolve
from safectrl.tasks.spec import (
    EMBODIMENTS, ConstraintSpec, Dynamics, EmbodimentMap, Episode, Grasp, Reward, Start, Target, TaskSpec, Workspace,
)

__all__ = ["EMBODIMENTS", "ConstraintSpec", "Dynamics", "EmbodimentMap", "Episode", "Grasp", "Reward", "Start",
           "Target", "TaskSpec", "Workspace", "builtin_names", "from_dict", "load", "resolve"]
