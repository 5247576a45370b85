"""
Compare your own safety filter
==============================

A safety filter written here, in this file, compared on circumnavigation with the built-in CBF,
the safety layer and SER, without editing safectrl: the filter is made into a method by
:func:`~safectrl.experiments.custom.filter_method` and named in the experiment by its import
path (``from = "module:OBJECT"``), exactly as a method of a package of your own would be. The
toolkit does the rest as for the built-in methods: the shared guiding policy the filter sits on,
training and evaluation episodes, the perturbed evaluation, the run's record (its settings and a
hash of this file) and the report's tables, figures and tests against SER.

Here the filter lives in this script, so its path is ``__main__:SLIDE`` and the runs go in this
process (``workers=1``: a pool's workers would not see this script's ``__main__``). A filter in a
module of a package (``my_pkg/filters.py``, ``from = "my_pkg.filters:METHOD"``) runs on any number
of workers, from ``safectrl compare`` too: see the tutorial, "Compare your own method".

The budget is tiny (two seeds, a few thousand steps): it shows the pipeline, not converged policies.
"""

# %%
# The filter: within ``distance`` of the tumour, the part of the guide's step that points into it
# is removed, so the tool tip slides along the boundary. Its settings are a frozen dataclass
# deriving from ``Settings`` (validated from its field metadata, recorded by every run).
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from safectrl import tasks
from safectrl.experiments.custom import filter_method
from safectrl.experiments.executors import run_grid
from safectrl.experiments.experiment import experiment_from_dict
from safectrl.experiments.methods.base import Settings
from safectrl.report import write_report


@dataclass(frozen=True)
class SlideSettings(Settings):
    distance: float = field(default=0.05, metadata={"range": (0.0, 1.0)})
    """Within this distance of a constraint (task units) the step towards it is removed."""


def make_slide(spec, settings):
    """The filter of one run: ``slide(obs, action) -> (action, intervened)``."""
    task = tasks.load(spec.task)
    constraints, dim = task.constraint_set(), task.dim
    steps = 1e-4 * np.eye(dim)

    def slide(obs, action):  # the action is the tool tip's velocity, in [-1, 1] per axis
        p = obs[:dim]
        if constraints.point_distance(p) >= settings.distance:
            return action, False
        normal = np.array([constraints.point_distance(p + h) - constraints.point_distance(p - h) for h in steps])
        normal /= np.linalg.norm(normal) + 1e-12  # away from the constraint
        inward = min(0.0, float(action @ normal))
        return action - inward * normal, inward < 0.0

    return slide


SLIDE = filter_method("slide", make_slide, settings=SlideSettings)

# %%
# The experiment, as an experiment file would say it (``[methods.slide] from = ...``): the filter
# beside the CBF, the safety layer and SER, two seeds, a tiny budget.
exp = experiment_from_dict({
    "experiment": {"tasks": ["circumnavigation"], "seeds": 2, "methods": ["ser", "slide", "cbf", "safety_layer"]},
    "budget": {"train_steps": 600, "guide_steps": 1000, "critic_steps": 4000, "critic_updates": 200,
               "eval_episodes": 3, "perturbed_episodes": 3, "eval_horizon": 150, "controller_episodes": 2,
               "hidden": 32, "train_horizon": 150},
    "methods": {"slide": {"from": "__main__:SLIDE", "distance": 0.08}, "safety_layer": {"updates": 300}},
}, source="this example")
root = Path(tempfile.mkdtemp(prefix="safectrl_own_method_"))
for r in run_grid(exp.specs(root), workers=1, progress=False):
    print(f"{r['method']:13s} seed {r['seed']}: {r['status']}")

# %%
# What the filter's run recorded: its import path, its settings, and the hash of the file that
# defines it (a change of this file would make the run "changed" at the next ``compare``).
import json  # noqa: E402

config = json.loads((root / "circumnavigation" / "slide" / "seed=0" / "config.json").read_text())
print(config["method_from"], config["settings"], config["method_code"]["files"])

# %%
# The report, as ``safectrl report`` writes it: the filter is a row of every table and a colour of
# every figure, and SER is tested against it as against every method.
paths = write_report(root, reps=200)
summary = pd.read_csv(paths.tables["summary_eval"])  # the evaluation episodes, without noise
columns = ["method", "episodes", "success_rate", "cv_mean", "stalled", "compute_time_per_step"]
print(summary[columns].to_string(index=False))
tests = pd.read_csv(paths.tables["wilcoxon_cv"])  # cumulative violations of SER against each method
print(tests[["method", "ser_mean", "other_mean", "p_value", "stars"]].to_string(index=False))
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
for ax, name in zip(axes, ("tradeoff_circumnavigation", "min_distance")):
    ax.imshow(mpimg.imread(paths.figures[name]))
    ax.axis("off")
fig.tight_layout()
