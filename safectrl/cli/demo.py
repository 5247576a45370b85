"""``safectrl demo``: every task on every embodiment it declares, rolled out with a random policy,
with a rendered picture of each scene and a trajectory plot over the true constraint.

It shows that each task builds, simulates, renders and reports its cost signal (``make scenes``);
``make demo`` is the comparison itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safectrl import tasks as _tasks
from safectrl.envs.env import SafeCtrlEnv
from safectrl.io import atomic_path, atomic_write_text


@dataclass
class RolloutSummary:
    task: str
    embodiment: str
    steps: int
    episodes: int
    violations: int
    successes: int
    min_distance: float
    seconds: float
    picture: str


def random_rollout(env: SafeCtrlEnv, steps: int, seed: int) -> tuple[RolloutSummary, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    paths, path = [], [env.tip_position]
    episodes = violations = successes = 0
    min_distance = np.inf
    t0 = time.perf_counter()
    # A random walk with momentum (a uniform policy barely leaves the start).
    a = np.zeros(env.dim)
    for _ in range(steps):
        a = np.clip(0.9 * a + 0.45 * rng.standard_normal(env.dim), -1, 1)
        _, _, terminated, truncated, info = env.step(a)
        path.append(info["tip_position"])
        min_distance = min(min_distance, info["constraint_distance"])
        if terminated or truncated:
            episodes += 1
            violations += int(info["violation"])
            successes += int(info["is_success"])
            paths.append(np.array(path))
            env.reset()
            path = [env.tip_position]
            a[:] = 0.0
    paths.append(np.array(path))
    summary = RolloutSummary(env.task.name, env.embodiment_name, steps, episodes, violations, successes,
                             float(min_distance), time.perf_counter() - t0, "")
    return summary, paths


def save_png(path: Path, image: np.ndarray) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        plt.imsave(tmp, image, format="png")


def plot_paths(spec: _tasks.TaskSpec, paths: list[np.ndarray], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safectrl.tasks.plotting import draw_constraints

    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    draw_constraints(ax, spec)
    for p in paths:
        ax.plot(p[:, 0], p[:, 1], lw=0.7, alpha=0.8)
    ax.set_title(title, fontsize=9)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def run_demo(out: Path, steps_point: int = 3000, steps_robot: int = 600, seed: int = 0,
             progress: bool = True) -> Path:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    combos = [(t, e) for t in _tasks.builtin_names() for e in _tasks.load(t).embodiments]
    rows = []
    for task, emb in tqdm(combos, desc="demo", disable=not progress):
        env = SafeCtrlEnv(task, embodiment=emb, render_mode="rgb_array", width=480, height=480)
        summary, paths = random_rollout(env, steps_point if emb == "point" else steps_robot, seed)
        env.reset(seed=seed)
        picture = out / f"scene_{task}_{emb}.png"
        save_png(picture, env.render())
        plot_paths(env.task, paths, out / f"paths_{task}_{emb}.png", f"{task} / {emb}: random policy")
        summary.picture = picture.name
        rows.append(summary)
        env.close()
    lines = [
        "# safectrl demo: random-policy rollouts", "",
        "Each task on each embodiment it declares, driven by a random walk policy (seed "
        f"{seed}). A violation ends an episode (the paper's termination rule).", "",
        "| task | embodiment | steps | episodes | violations | successes | min distance | steps/s | scene | paths |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r.task} | {r.embodiment} | {r.steps} | {r.episodes} | {r.violations} | {r.successes} | "
                     f"{r.min_distance:.3f} | {r.steps / r.seconds:,.0f} | ![]({r.picture}) | "
                     f"![](paths_{r.task}_{r.embodiment}.png) |")
    report = atomic_write_text(out / "README.md", "\n".join(lines) + "\n")
    return report
