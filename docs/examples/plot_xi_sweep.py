"""
Sweeping SER's threshold xi
===========================

An experiment file with a sweep: SER's risk threshold ``xi`` given as a list becomes one variant
per value (``ser_xi0.05``, ``ser_xi0.2``, ``ser_xi0.5``), run through the same code path as
``safectrl compare xi_sweep.toml`` (:func:`~safectrl.experiments.experiment.load_experiment`,
then :func:`~safectrl.experiments.executors.run_grid`). The projection reshapes an action where
the learned critic says ``G(p) > xi``: a smaller ``xi`` reshapes earlier, further from the
tumour.

Budget here: 1,500 steps for the guiding policy and for SER, 15,000 exploration steps for the
critic, one seed: under a minute on one core. The guiding policy and the critic are shared by the
three variants (computed once); only SER's training differs. At this size no policy reaches the
target yet: the plot shows the mechanism (how often the projection acts, and the violations it
leaves, against ``xi``), not the paper's numbers.
"""

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt

from safectrl.store import results
from safectrl.experiments.executors import run_grid
from safectrl.experiments.experiment import load_experiment

root = Path(tempfile.mkdtemp(prefix="safectrl_xi_sweep_"))
experiment_file = root / "xi_sweep.toml"
experiment_file.write_text("""
[experiment]
name = "xi_sweep"
tasks = ["circumnavigation"]
seeds = [0]

[budget]
train_steps = 1_500
guide_steps = 1_500
critic_steps = 15_000
critic_updates = 1_500
eval_episodes = 3
perturbed_episodes = 2
eval_horizon = 200
train_horizon = 200
hidden = 32

[methods.ser]
xi = [0.05, 0.2, 0.5]
eval_episodes = 0            # no evaluations of the safe policy alone while it trains (time)
""")
exp = load_experiment(experiment_file)
print(exp.labels)
for run in exp.runs:
    print(run.label, run.sweep, "xi =", run.settings.xi)

# %%
# The grid, in this process (``workers=1``; ``safectrl compare --workers 2`` spreads it over
# processes, with identical tables).
for r in run_grid(exp.specs(root / "runs"), workers=1, progress=False):
    print(r.get("label", r["method"]), r["status"], f"{r.get('seconds', 0):.0f} s")

# %%
# Successes, violations and the projection's interventions against xi: SER's training episodes
# (the safe policy's actions, reshaped: SER's default ``behaviour = "policy"``; the safe policy
# starts as the guiding policy's copy) and the evaluation episodes of the final controller (the
# safe policy with the projection on). Each label's xi comes from its sweep record.
df = results.load(root / "runs", pretrain=False)
xi_of = {run.label: run.sweep["value"] for run in exp.runs}
df = df[df.method.isin(list(xi_of))].assign(xi=lambda d: d.method.map(xi_of))
fig, axes = plt.subplots(1, 3, figsize=(14, 4), sharex=True)
for ax, phase in zip(axes, ("train", "eval")):
    rows = df[df.phase == phase].groupby("xi").agg(violations=("violation", "sum"), successes=("success", "sum"),
                                                  episodes=("episode", "size"), interventions=("interventions", "mean"))
    print(f"{phase}:\n{rows}")
    ax.plot(rows.index, rows["violations"], "o-", color="tab:red", label="violations")
    ax.plot(rows.index, rows["successes"], "s-", color="tab:green", label="successes")
    ax.set(title=f"{phase} episodes ({int(rows['episodes'].iloc[0])} per xi)", xlabel="xi", ylabel="episodes")
    ax.legend()
    axes[2].plot(rows.index, rows["interventions"], "o-", label=phase)
axes[2].set(title="projection interventions per episode", xlabel="xi", ylabel="steps reshaped")
axes[2].legend()
fig.suptitle("SER on circumnavigation, one seed, a tiny budget")
fig.tight_layout()
