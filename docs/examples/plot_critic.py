"""
Learning the constraint and projecting a risky action
=====================================================

The first two steps of Safe Experience Reshaping (SER, paper section IV-A and IV-B):

1. explore circumnavigation with random targets and learn the constraint critic ``G(p)``, the
   discounted probability of a violation from tool-tip position ``p``, by the Bellman loss of
   the paper's equation (4);
2. compile ``G`` and its gradient into CasADi, and project a risky action onto the tangent
   space of the learned constraint manifold.

Budget here: 60,000 exploration steps and 3,000 updates (a few seconds); that is the default
budget, whose learned risky set ``{G > xi}`` matches the tumour dilated by one control step with
an intersection over union of about 0.98 and no miss inside the tumour.
"""

# %%
# Explore, learn, score.
import matplotlib.pyplot as plt
import numpy as np
import torch

from safectrl.critic import plot_heatmap, to_casadi, train_for_task
from safectrl.control.filters import CasadiRisk, SERProjection

torch.set_num_threads(1)
critic, report = train_for_task("circumnavigation", seed=0)
score = report.score
print(f"{report.transitions} transitions ({report.violations} violations), trained in {report.seconds:.1f} s")
print(f"learned risky set vs the dilated tumour: IoU {score.iou:.3f}, missed inside: {score.miss_fraction:.3f}")

# %%
# Compile to CasADi and build the projection (mode "tangent": the paper's equations 6-8).
fn = to_casadi(critic)
xi = critic.config.xi
ser = SERProjection(CasadiRisk(fn), xi=xi, dim=2, mode="tangent")
half = SERProjection(CasadiRisk(fn), xi=xi, dim=2, mode="halfspace", k=0.5)

# Walk in from the start toward the tumour until G exceeds xi: the edge of the risky band.
direction = np.array([0.94, -0.34])
p = np.array([-0.45, 0.25])
while float(fn(p)[0]) <= xi:
    p = p + 0.002 * direction
a_g = np.array([1.0, 0.3])  # the guiding policy heads into the tumour, obliquely
obs = np.concatenate([p, np.zeros(2), [0.8, 0.0]])
# %%
# Compile once before timing: the first call of a filter pays for its set-up.
ser.filter(obs, a_g)
tangent, recover = ser.filter(obs, a_g), half.filter(obs, a_g)
print(f"p = {np.round(p, 3)}, true distance to the tumour {np.linalg.norm(p) - 0.3:.3f}")
print(f"G(p) = {tangent.value:.3f} vs xi = {xi}: intervened={tangent.intervened} ({tangent.status}, "
      f"{tangent.solve_time * 1e6:.0f} us)")
g, dg = fn(p)
print("grad G . a: nominal %.3f, tangent %.1e, halfspace %.3f" % (float(dg.T @ a_g), float(dg.T @ tangent.action),
                                                                  float(dg.T @ recover.action)))

# %%
# The learned geometry (heatmap of ``G``, the ``xi`` contour) over the true tumour, and the
# projection of the risky action: the nominal (red), the tangent-space projection (blue), the
# recovering half-space projection (green, drawn wider: here it turns the tangent slightly outward).
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.6))
plot_heatmap(ax1, critic, "circumnavigation", xi=xi)
ax1.set_title("learned G(p) and {G = xi}, true tumour outlined")
plot_heatmap(ax2, critic, "circumnavigation", xi=xi, colorbar=False)
scale = 0.22
for action, colour, width, label in ((a_g, "tab:red", 0.008, "nominal a_g"),
                                     (recover.action, "tab:green", 0.012, "half-space projection"),
                                     (tangent.action, "tab:blue", 0.004, "tangent projection")):
    ax2.arrow(*p, *(scale * action), width=width, color=colour, length_includes_head=True, label=label)
ax2.plot(*p, "wo", ms=4)
ax2.set_xlim(p[0] - 0.3, p[0] + 0.3)
ax2.set_ylim(p[1] - 0.3, p[1] + 0.3)
ax2.legend(loc="lower left", fontsize=8)
ax2.set_title("projecting one risky action")
fig.tight_layout()
