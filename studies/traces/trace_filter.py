"""One evaluation episode of the CBF filter over a run's guiding policy, traced: where the tip is,
the barrier's value, the guide's action (its normal and tangential parts), the filtered action,
the solve's status and the tangential bias's direction, every ``--every`` steps.

    python studies/traces/trace_filter.py GRID/navigation/cbf/seed=1 --bias 0.6

(``GRID``: the paper grid's working folder, which holds the guides' checkpoints that
``results/paper`` leaves out.)

The guide is the run's own (its shared stage, found by the run's recorded spec; ``--guide``: another
``checkpoint.pt``). Its checkpoint is copied to a temporary file and loaded from there (a finished
SAC checkpoint loads and trains nothing), so the run's folder and its shared stages are only read;
a run whose guide is not in its folder is an error, not a guide trained for the trace.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
from pathlib import Path

import numpy as np

from safectrl import tasks
from safectrl.control.filters import CBFFilter, barrier_function
from safectrl.experiments.episodes import make_env
from safectrl.experiments.recorded import spec_from_run
from safectrl.experiments.guide_stage import guide_env_fn
from safectrl.experiments.guide_stage import guide_config, guide_payload
from safectrl.experiments.stage_store import shared_dir
from safectrl.rl import sac


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a CBF run folder (<root>/<task>/cbf/seed=<k>)")
    p.add_argument("--guide", type=Path, help="a guide's checkpoint.pt (default: the run's own)")
    p.add_argument("--bias", type=float, default=0.0, help="tangent_bias (0: off)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--every", type=int, default=50)
    a = p.parse_args()
    spec = spec_from_run(a.run)
    s, task = spec.resolved_settings, tasks.load(spec.task)
    guide = a.guide or shared_dir(spec, "guide", guide_payload(spec)) / "checkpoint.pt"
    if not guide.is_file():
        raise SystemExit(f"trace_filter: no guide checkpoint at {guide}; give one with --guide")
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "checkpoint.pt"
        shutil.copyfile(guide, copy)
        policy = sac.train(guide_env_fn(spec),
                           dataclasses.replace(guide_config(spec), checkpoint_path=str(copy))).policy
    cbf = CBFFilter(barrier_function(task.constraint_set()), dim=task.dim, alpha=s.alpha, margin=s.margin,
                    max_step=task.dynamics.max_step, tangent_bias=a.bias)
    env = make_env(spec)
    obs, _ = env.reset(seed=spec.seed + 1000)
    cbf.reset()
    print(f"{spec.task} seed {spec.seed}, target {task.target.position}, tangent_bias {a.bias}")
    for k in range(a.steps):
        act = np.asarray(policy.act(obs, deterministic=True), float)
        h, g = cbf.barrier.value_and_grad(obs[:task.dim])
        r = cbf.filter(obs, act)
        if k % a.every == 0:
            n = g / (np.linalg.norm(g) + 1e-12)
            t = None if cbf._tangent is None else np.round(cbf._tangent, 2)
            print(f"{k:5d} p={np.round(obs[:task.dim], 3)} h={h:.3f} a={np.round(act, 2)} a.n={act @ n:+.2f} "
                  f"|a_t|={np.linalg.norm(act - (act @ n) * n):.2f} filtered={np.round(r.action, 2)} {r.status} "
                  f"bias direction={t}")
        obs, _, term, trunc, info = env.step(r.action)
        if term or trunc:
            print(f"end at step {k}: success {bool(info.get('is_success'))}")
            break
    print(f"interventions {cbf.interventions} of {cbf.calls} steps")


if __name__ == "__main__":
    main()
