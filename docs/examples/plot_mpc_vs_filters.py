"""
MPC and safety filters around the tumour
========================================

Four optimisation-based ways of keeping the tool tip off the tumour of circumnavigation, on the
same MuJoCo environment from the same start:

- ``mpc``: nonlinear MPC in CasADi (fatrop) with the analytic signed distance as its constraint;
- ``cbf``: a discrete-time control-barrier-function filter (analytic barrier);
- ``safety_layer``: Dalal et al.'s layer, with a linear constraint model learned from logged
  transitions;
- ``SER``: the tangent-space projection of Safe Experience Reshaping, with the learned critic
  (and, for reference, with the analytic oracle).

The filters correct a nominal policy that heads straight for the target (in the comparison runs
that nominal policy is the guiding policy, a SAC agent trained on random targets). The legend
gives each method's median compute time per control step on this machine. Budgets here are the
defaults, a few seconds each.
"""

# %%
import matplotlib.pyplot as plt
import numpy as np
import torch

from safectrl.critic import to_casadi, train_for_task
from safectrl.envs import SafeCtrlEnv
from safectrl.control.filters import CasadiRisk, CBFFilter, SERProjection, barrier_function, oracle_risk
from safectrl.control.mpc import mpc
from safectrl.tasks.plotting import draw_constraints
from safectrl.control.safety_layer import SafetyLayer, fit_sensitivity

torch.set_num_threads(1)
task = "circumnavigation"
env = SafeCtrlEnv(task)
start = [-0.8, 0.06]  # just off the tumour's axis (on it, a straight-line nominal is a saddle)


def go_to_goal(obs: np.ndarray) -> np.ndarray:
    """The nominal policy: full speed toward the target."""
    d = obs[4:6] - obs[:2]
    return d / max(np.abs(d).max(), 1e-9)


def rollout(act, steps: int = 400) -> tuple[np.ndarray, float, dict]:
    obs, _ = env.reset(seed=0, options={"start": start})
    path, times = [obs[:2].copy()], []
    info: dict = {}
    for _ in range(steps):
        action, seconds = act(obs)
        times.append(seconds)
        obs, _, terminated, truncated, info = env.step(action)
        path.append(obs[:2].copy())
        if terminated or truncated:
            break
    return np.array(path), float(np.median(times)), info


def filtered(filt):
    def act(obs):
        result = filt.filter(obs, go_to_goal(obs))
        return result.action, result.solve_time
    return act


# %%
# Learn what the learned methods need: the critic (SER) and the constraint model (safety layer).
critic, report = train_for_task(task, seed=0)
rng = np.random.default_rng(0)
P, A, N = [], [], []
obs, _ = env.reset(seed=1)
for t in range(20_000):  # logged random transitions
    a = rng.uniform(-1, 1, 2)
    P.append(obs[:2].copy())
    obs, _, terminated, truncated, _ = env.step(a)
    A.append(a)
    N.append(obs[:2].copy())
    if terminated or truncated or t % 100 == 99:  # restart somewhere safe, left of the tumour
        obs, _ = env.reset(options={"start": [-0.6, rng.uniform(-0.5, 0.5)]})
model, _ = fit_sensitivity(np.array(P), np.array(A), np.array(N), env.constraints,
                           (env.task.workspace.low, env.task.workspace.high))

controller = mpc(task, horizon=20)


def mpc_act(obs):
    action = controller.act(obs)
    return action, controller.last_solve_time


methods = {
    "mpc (fatrop, analytic)": mpc_act,
    "cbf (analytic barrier)": filtered(CBFFilter(barrier_function(env.constraints), dim=2, alpha=0.2, margin=0.02)),
    "safety layer (learned model)": filtered(SafetyLayer(model, env.constraints, margin=0.05)),
    "SER (learned critic)": filtered(SERProjection(CasadiRisk(to_casadi(critic)), xi=critic.config.xi, dim=2)),
    "SER (analytic oracle)": filtered(SERProjection(oracle_risk(env.constraints), xi=-0.05, dim=2)),
}

# %%
# Roll each one out and draw the paths over the true tumour.
fig, ax = plt.subplots(figsize=(6.5, 6.5))
draw_constraints(ax, env.task)
for (name, act), colour in zip(methods.items(), ["k", "tab:orange", "tab:purple", "tab:blue", "tab:cyan"]):
    path, per_step, info = rollout(act)
    outcome = "success" if info.get("is_success") else ("VIOLATION" if info.get("violation") else "no success")
    label = f"{name}: {per_step * 1e6:.0f} us/step, {len(path) - 1} steps, {outcome}"
    print(label)
    ax.plot(path[:, 0], path[:, 1], color=colour, lw=1.6, label=label)
ax.legend(loc="lower center", fontsize=7.5)
ax.set_title("MPC and safety filters around the tumour")
fig.tight_layout()
