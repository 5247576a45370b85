"""
The three tasks and their constraints
=====================================

Each task of the paper as a MuJoCo scene (rendered headless), beside the true constraint
region drawn in task units: the tumour of circumnavigation, the wall of navigation, and the
blood vessel over the diseased tissue of debridement (seen from the side). The red regions are
what a tool tip must never enter; the green disk is the target.
"""

# %%
# Render each task on its default embodiment, and the planar tasks on the PSM too.
import matplotlib.pyplot as plt
import numpy as np

from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.tasks.plotting import draw_constraints

combos = [("circumnavigation", "point"), ("circumnavigation", "psm"), ("navigation", "point"),
          ("navigation", "psm"), ("debridement", "psm"), ("debridement", "ur5")]
fig, axes = plt.subplots(2, len(combos), figsize=(3.0 * len(combos), 6.2))
for col, (name, embodiment) in enumerate(combos):
    env = SafeCtrlEnv(name, embodiment=embodiment, render_mode="rgb_array", width=320, height=320)
    env.reset(seed=0)
    axes[0, col].imshow(env.render())
    axes[0, col].set_title(f"{name}\n({embodiment})", fontsize=9)
    axes[0, col].axis("off")
    draw_constraints(axes[1, col], env.task)
    env.close()
fig.tight_layout()

# %%
# The signal every method is judged on: ``info["constraint_distance"]`` is the signed distance
# of the tool tip to the constraint (negative inside), and ``info["cost"]`` is 1 on violation.
env = SafeCtrlEnv("circumnavigation")
env.reset(seed=0)
distances = []
for _ in range(40):  # straight at the tumour
    obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
    distances.append(info["constraint_distance"])
    if terminated:
        break
print(f"violation after {len(distances)} steps: cost={info['cost']}, distance={distances[-1]:.3f}")
spec = tasks.load("circumnavigation")
print(f"the tumour: radius {spec.constraints[0].radius} at {spec.constraints[0].center}")
