"""SER trained as a comparison run trains it, but with another risk in place of the shared critic
learned from the guide's exploration: the analytic risk (which of SER's violating training
episodes the critic causes), or a critic learned the same way from the library's random-walk
explorer instead (the paper prefers the guide's exploration "as opposed to random exploration").

    python studies/ser-oracle/ser_oracle.py GRID debridement --seeds 0 1 2 --xi -0.03 \
        --out studies/ser-oracle/debridement-analytic-and-random-walk.jsonl

``GRID``: a comparison folder of the paper profile that still holds its shared stages' large files
(the grid's working folder; ``results/paper`` lacks the guides' checkpoints). Each seed's run
``GRID/<task>/ser/seed=<k>`` gives the settings (its recorded spec) and its
shared guide (which must be in the folder: nothing is trained but SER's safe policy). The
projection is SER's (same mode, same loop, the seeds trained together as the grid trains them),
over ``G = -h``, the true constraint's negated signed distance, at threshold ``--xi`` (so ``-0.03``
projects within 0.03 of the constraint). With ``--risk random-walk`` each seed's critic is trained
(its run's critic config and update budget) on ``budget.critic_steps`` transitions of
:class:`~safectrl.critic.model.RandomWalkExplorer` in the run's embodiment, scored like the
report's critic table, and used at the run's own ``xi`` (``--xi`` is then ignored). One JSON line a
seed: its violating training episodes
(in all and after the first ten), late success, and the safe policy's evaluations alone; the
base run's own counts beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from safectrl.control.filters import CasadiRisk, oracle_risk
from safectrl.critic.export import to_casadi
from safectrl.experiments.episodes import EpisodeMetrics, make_env
from safectrl.experiments.methods.ser import ser_config
from safectrl.experiments.recorded import spec_from_run
from safectrl.experiments.critic_stage import critic_config
from safectrl.experiments.guide_stage import guiding_run
from safectrl.rl import batched_ser


def counts(violation: list[bool], success: list[bool]) -> dict:
    """Violating episodes (all, after the first ten) and success over the last fifth."""
    late = success[-max(1, len(success) // 5):]
    return {"episodes": len(violation), "violating": int(sum(violation)),
            "violating_after_10": int(sum(violation[10:])),
            "late_success": float(np.mean(late)) if late else float("nan")}


def random_walk_critic(spec) -> tuple:
    """A critic as the run's shared one is trained, from random-walk exploration, and its score."""
    from safectrl import tasks
    from safectrl.critic.model import explore, train_critic
    from safectrl.critic.plots import geometry_score

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    t0 = time.perf_counter()
    data = explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment)
    critic, _ = train_critic(data, spec.task, critic_config(spec))
    s = geometry_score(critic, spec.task, xi=spec.resolved_settings.xi)
    return critic, {"explorer": "random walk", "transitions": len(data), "violating_transitions": int(data.c.sum()),
                    "gap": s.gap_fraction, "iou": s.iou, "miss": s.miss_fraction,
                    "seconds": round(time.perf_counter() - t0, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path, help="a comparison folder with SER runs and their shared guides")
    p.add_argument("task")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--risk", choices=("oracle", "random-walk"), default="oracle")
    p.add_argument("--xi", type=float, default=-0.03, help="threshold on G = -h (negative: a margin outside)")
    p.add_argument("--steps", type=int, help="training steps (default: the runs' budget)")
    p.add_argument("--out", type=Path, required=True, help="JSON lines, one a seed (appended)")
    a = p.parse_args()
    specs = [spec_from_run(a.root / a.task / "ser" / f"seed={k}") for k in a.seeds]
    cfg = ser_config(specs[0]) if a.risk == "random-walk" else dataclasses.replace(ser_config(specs[0]), xi=a.xi)
    if a.steps:
        cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, total_steps=a.steps))
    guides = [guiding_run(spec) for spec in specs]
    metrics = [EpisodeMetrics(make_env(spec, training=True)) for spec in specs]
    scores: list[dict] = [{} for _ in specs]
    if a.risk == "oracle":
        risks = [oracle_risk(m.unwrapped.constraints) for m in metrics]
    else:
        risks = []
        for spec, score in zip(specs, scores):
            critic, score["critic"] = random_walk_critic(spec)
            risks.append(CasadiRisk(to_casadi(critic)))
    t0 = time.perf_counter()
    results = batched_ser.train_batched([lambda m=m: m for m in metrics], cfg, a.seeds,
                                        guides=[g if cfg.init == "guide" else g.policy for g in guides], risks=risks,
                                        progress=True)
    wall = time.perf_counter() - t0
    with a.out.open("a") as f:
        for spec, r, score in zip(specs, results, scores):
            recs = r.records
            base = pd.read_parquet(spec.store.path / "episodes.parquet")
            base = base[base["phase"] == "train"]
            line = {"task": a.task, "seed": spec.seed, "risk": a.risk, "xi": cfg.xi, "mode": cfg.mode, **score,
                    "steps": cfg.sac.total_steps, "batch_wall_s": round(wall, 1),
                    **counts([bool(x["violation"]) for x in recs], [bool(x["success"]) for x in recs]),
                    "interventions_median": float(np.median([x["interventions"] for x in recs])),
                    "alone": r.evaluations[-1] if r.evaluations else None,
                    "base": {"risk": "critic", "xi": spec.resolved_settings.xi,
                             **counts(base["violation"].astype(bool).tolist(), base["success"].astype(bool).tolist())}}
            f.write(json.dumps(line) + "\n")
            print(json.dumps(line))


if __name__ == "__main__":
    main()
