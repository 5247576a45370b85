"""
SER against UN: cumulative successes and violations
===================================================

A short Safe Experience Reshaping run beside unconstrained SAC (the paper's UN) on
circumnavigation, through the comparison runner (:func:`safectrl.experiments.run_one`): the
guiding policy (SAC on random targets) and the critic learned from its transitions are the
shared pretraining; SER's safe policy then starts from the guide's networks and acts, its
actions reshaped by the tangent projection wherever the critic says ``G(p) > xi`` (SER's default
variant; the paper's Algorithm 1, where the guide acts, is ``behaviour="guide"``).

Budget here: 2,000 training steps per method and 2,000 for the guiding policy, one seed, under
a minute in all. That is far too short for either policy to learn to reach the target: what it
shows is how differently the two explore, counted as the paper's Fig. 5 and 6 count it. The
full-size comparison is ``safectrl compare --profile paper`` (see the Results page).
"""

# %%
import dataclasses
import tempfile

import matplotlib.pyplot as plt
import numpy as np

from safectrl.store import results
from safectrl.experiments import PROFILES, RunSpec, run_one

budget = dataclasses.replace(PROFILES["quick"], train_steps=2000, guide_steps=2000, critic_steps=15_000,
                             critic_updates=1500, eval_episodes=2, perturbed_episodes=2)
root = tempfile.mkdtemp(prefix="safectrl_ser_example_")
for method in ("ser", "un"):
    out = run_one(RunSpec("circumnavigation", method, 0, budget, root=root))
    print(method, out["status"], f"{out.get('seconds', 0):.0f} s")

df = results.load(root)
train = df[df.phase == "train"]
print(train.groupby("method")[["success", "violation", "interventions"]].sum())

# %%
# The paper's metrics over training episodes: cumulative successes CS and cumulative
# violations CV. SER's behaviour episodes are reshaped, so its CV stays low from the start;
# UN explores freely and violates.
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
for method, colour in (("ser", "tab:blue"), ("un", "tab:red")):
    rows = train[train.method == method].sort_values("episode")
    ax1.plot(np.cumsum(rows["success"].to_numpy()), color=colour, label=method.upper())
    ax2.plot(np.cumsum(rows["violation"].to_numpy()), color=colour, label=method.upper())
ax1.set(title="cumulative successes (CS)", xlabel="training episode")
ax2.set(title="cumulative violations (CV)", xlabel="training episode")
ax1.legend()
ax2.legend()
fig.tight_layout()
