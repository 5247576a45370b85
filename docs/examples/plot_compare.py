"""
A small comparison and its report
=================================

The comparison runner on a small grid: four methods on circumnavigation, two seeds, through the same
code path as ``safectrl compare`` (``run_grid`` with the local executor), then
``safectrl report``'s figures and tables.

Budget here: 2,000 training steps per run (about a minute in all); the learning methods are far from
converged at this size. ``make demo`` runs every method on every task with 3 seeds (the quick
profile, about 15 minutes), ``--profile paper`` the paper's budgets with 10 seeds.
"""

# %%
import dataclasses
import tempfile
from pathlib import Path

import matplotlib.image as mpimg
import matplotlib.pyplot as plt

from safectrl.experiments.executors import run_grid
from safectrl.experiments import PROFILES, RunSpec
from safectrl.report import summary_table, write_report
from safectrl.store import results

budget = dataclasses.replace(PROFILES["quick"], train_steps=2000, guide_steps=2000, critic_steps=15_000,
                             critic_updates=1000, eval_episodes=2, perturbed_episodes=5)
root = Path(tempfile.mkdtemp(prefix="safectrl_compare_example_"))
specs = [RunSpec("circumnavigation", m, s, budget, root=str(root))
         for m in ("un", "ppo_lag", "cbf", "mpc") for s in (0, 1)]
# workers=1 runs in this process (an example script has no ``__main__`` guard for a process pool);
# ``safectrl compare --workers 2`` spreads the same runs over processes, with identical tables.
for r in run_grid(specs, workers=1, progress=False):
    print(r["method"], r["seed"], r["status"])

# %%
# The summary table (training episodes), as the report writes it.
table = summary_table(results.load(root))
print(table.to_string())

# %%
# The report's figures: learning curves, cumulative violations, and the minimum distance to the
# tumour under observation noise and action perturbation (the analogue of the paper's Fig. 8).
paths = write_report(root)
fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
for ax, name in zip(axes, ("learning_curves", "cumulative_violations", "min_distance")):
    ax.imshow(mpimg.imread(paths.figures[name]))
    ax.axis("off")
fig.tight_layout()
print("report:", paths.markdown)
