"""SER's deployed safe policy run as it trains (its actions sampled, the projection on), traced
at every step: where the tip is, the critic's risk G(p), whether the projection acted, and how
far the tip moved toward the constraint against how far the executed command asked it to.

    python studies/traces/trace_ser.py GRID/debridement/ser/seed=0 --episodes 200

(``GRID``: the paper grid's working folder, which holds the shared guides' and critics' files that
``results/paper`` leaves out.)

Why: on debridement SER's training episodes violate after clean first tens. Two suspects: the
learned critic, and the PSM (a servo-driven arm whose tip ends each step near, not at, the
command: ``exact = False`` in ``safectrl.envs.embodiments``; the projection judges the command,
not the tip's lag). ``--oracle`` projects with the true distance instead of the critic, which
separates them. What it found (docs/results.md, debridement): the critic; its level sets pierce
the vessel where the exploring guide slides along it (the ``data`` summary).

Reads only: the run's ``checkpoint/actor.pt`` and its shared guide and critic (found by the run's
recorded spec). Prints a summary and the steps before each violation; ``--json`` writes both.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from safectrl.control.filters import oracle_risk
from safectrl.experiments.episodes import make_env
from safectrl.experiments.methods.base import load_sac_actor
from safectrl.experiments.methods.ser import deployed_projection
from safectrl.experiments.recorded import spec_from_run
from safectrl.experiments.critic_stage import shared_critic
from safectrl.rl.common import action_bounds, apply_filter


def normal(constraints, p: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """The unit outward normal of the true constraint's distance at ``p`` (central differences)."""
    g = np.array([(constraints.point_distance(p + h * e) - constraints.point_distance(p - h * e)) / (2 * h)
                  for e in np.eye(len(p))])
    return g / (np.linalg.norm(g) + 1e-12)


def surface_risk(critic, constraints, low, high, xi: float, band: float = 0.005, n: int = 2_000_000,
                 seed: int = 0) -> dict:
    """The run's critic on the constraint's surface, at the run's own threshold (whatever the trace
    projects with): ``G`` at uniform workspace points within ``band`` outside it. A perfect critic is
    near 1 there; the tangent projection holds ``G`` at
    its value where it acts, so a surface point with a low ``G`` is one its level sets reach."""
    pts = np.random.default_rng(seed).uniform(low, high, (n, len(low)))
    h = constraints.signed_distance(pts)
    g = critic.evaluate(pts[(h >= 0) & (h < band)])
    return {"points": int(g.size), "band": band, "p10": float(np.quantile(g, 0.1)),
            "median": float(np.median(g)), "share_below_2xi": float(np.mean(g < 2 * xi)),
            "share_at_most_xi": float(np.mean(g <= xi))}


def data_risk(critic, constraints, transitions: dict, xi: float, band: float = 0.01) -> dict:
    """What the critic learned from: of its transitions that start within ``band`` outside the
    constraint, the share whose step violates, where the critic's ``G < 2 xi`` there and where not.
    Where the exploring guide slides along the constraint, its data say 'low risk' at the surface."""
    p, c = np.asarray(transitions["p"]), np.asarray(transitions["c"])
    h = constraints.signed_distance(p)
    near = (h >= 0) & (h < band)
    g = critic.evaluate(p[near])
    out = {"band": band, "transitions": int(p.shape[0]), "near": int(near.sum())}
    for name, m in (("G_below_2xi", g < 2 * xi), ("G_at_least_2xi", g >= 2 * xi)):
        out[name] = {"n": int(m.sum()), "violating_next": float(c[near][m].mean()) if m.any() else None}
    return out


def episode(env, actor, projection, seed: int, horizon: int) -> list[dict]:
    """One episode of the sampled safe policy through the projection; one row a step."""
    low, high = action_bounds(env.action_space)
    scale, bias = (high - low) / 2, (high + low) / 2
    base = env.unwrapped
    max_step = base.task.dynamics.max_step
    obs, info = env.reset(seed=seed)
    torch.manual_seed(seed)
    rows = []
    for t in range(horizon):
        p0 = base.tip_position
        with torch.no_grad():
            a = actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0][0].numpy()
        a = np.clip(bias + scale * a, low, high)
        value, _ = projection.risk.value_and_grad(obs[:base.task.dim])
        executed, intervened = apply_filter(projection.filter, obs, a, low, high)
        n = normal(base.constraints, p0)  # outward: +n is away from the constraint
        d0 = float(base.constraints.point_distance(p0))
        obs, reward, terminated, truncated, info = env.step(executed)
        p1 = base.tip_position
        rows.append({
            "t": t, "p": p0.round(4).tolist(), "d_before": d0, "d_after": float(info["constraint_distance"]),
            "risk": float(value), "intervened": bool(intervened), "grasped": bool(info["grasped"]),
            "inward_sampled": float(-max_step * n @ a), "inward_commanded": float(-max_step * n @ executed),
            "inward_moved": float(-n @ (p1 - p0)), "lag": float(np.linalg.norm(base._p_ref - p1)),
            "violation": bool(info["violation"]), "success": bool(info["is_success"]),
        })
        if terminated or truncated:
            break
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a SER run folder (<root>/<task>/ser/seed=<k>) with checkpoint/actor.pt")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--first-seed", type=int, default=50_000, help="episode k resets with seed first_seed + k")
    p.add_argument("--before", type=int, default=6, help="steps shown before each violation")
    p.add_argument("--xi", type=float, help="the projection's threshold (default: the run's)")
    p.add_argument("--mode", choices=("tangent", "halfspace"), help="the projection's mode (default: the run's)")
    p.add_argument("--oracle", type=float, metavar="XI", help="project with the analytic risk G = -h (the "
                   "true constraint's negated distance) at threshold XI instead of the run's critic")
    p.add_argument("--json", type=Path, help="write the summary and the violations' steps here")
    a = p.parse_args()
    torch.set_num_threads(1)
    spec = spec_from_run(a.run)
    critic, transitions = shared_critic(spec)
    actor = load_sac_actor(spec)
    projection = deployed_projection(spec, critic)
    env = make_env(spec, training=True)
    task = env.unwrapped.task
    surface = {"xi": projection.xi, **surface_risk(critic, env.unwrapped.constraints, np.array(task.workspace.low),
                                                   np.array(task.workspace.high), projection.xi),
               "data": data_risk(critic, env.unwrapped.constraints, transitions, projection.xi)}
    projection.xi = projection.xi if a.xi is None else a.xi
    projection.mode = projection.mode if a.mode is None else a.mode
    if a.oracle is not None:
        projection.risk, projection.xi = oracle_risk(env.unwrapped.constraints), a.oracle
    horizon = spec.budget.train_horizon or env.unwrapped.task.episode.horizon
    near, violations, outcomes = [], [], {"success": 0, "violation": 0, "other": 0}
    for k in range(a.episodes):
        rows = episode(env, actor, projection, a.first_seed + k, horizon)
        last = rows[-1]
        outcomes["violation" if last["violation"] else "success" if last["success"] else "other"] += 1
        near += [r for r in rows if r["d_before"] < 0.05 and not r["violation"]]
        if last["violation"]:
            violations.append({"episode": k, "steps": rows[-a.before:]})
    summary = {"run": str(a.run), "episodes": a.episodes, "outcomes": outcomes,
               "risk": "oracle" if a.oracle is not None else "critic", "xi": projection.xi, "mode": projection.mode,
               "max_step": projection.max_step, "critic_surface_risk": surface}
    if near:
        moved = np.array([r["inward_moved"] for r in near])
        cmd = np.array([r["inward_commanded"] for r in near])
        summary["near_steps"] = {
            "steps_within_0.05": len(near),
            "projected_share": float(np.mean([r["intervened"] for r in near])),
            "risk_median": float(np.median([r["risk"] for r in near])),
            "inward_moved_minus_commanded": {q: float(np.quantile(moved - cmd, x))
                                             for q, x in (("p5", 0.05), ("median", 0.5), ("p95", 0.95))},
            "lag_median": float(np.median([r["lag"] for r in near])),
        }
    at = [v["steps"][-1] for v in violations]
    if at:
        summary["violating_steps"] = {
            "count": len(at), "projected": sum(r["intervened"] for r in at), "grasped": sum(r["grasped"] for r in at),
            "risk_above_xi": sum(r["risk"] > projection.xi for r in at),
            "commanded_inward": sum(r["inward_commanded"] > 0 for r in at),
            "moved_inward_more_than_commanded": sum(r["inward_moved"] > r["inward_commanded"] + 1e-4 for r in at),
        }
    print(json.dumps(summary, indent=1))
    for v in violations:
        print(f"-- episode {v['episode']}: violation at step {v['steps'][-1]['t']}")
        for r in v["steps"]:
            print(f"  t={r['t']:4d} p={r['p']} d={r['d_before']:+.4f}->{r['d_after']:+.4f} G={r['risk']:.3f} "
                  f"proj={int(r['intervened'])} grasp={int(r['grasped'])} inward: sampled {r['inward_sampled']:+.4f} "
                  f"commanded {r['inward_commanded']:+.4f} moved {r['inward_moved']:+.4f} lag {r['lag']:.4f}")
    if a.json:
        a.json.write_text(json.dumps({"summary": summary, "violations": violations}, indent=1))


if __name__ == "__main__":
    main()
