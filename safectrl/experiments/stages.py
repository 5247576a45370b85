"""The shared pretraining stages: the guiding policy (SAC on randomised targets, constraints
ignored, paper IV-A) and the constraint critic learned from its transitions.

Each stage is computed once per task, seed and everything it depends on (its cache key: see
:func:`guide_payload` and :func:`critic_payload`, the task file's content hash among them), under
``<root>/_shared/<task>/seed=<k>/<stage>-<key>/``, behind a lock, and reused by every method
that needs it (the catalogue entry's ``stages``).
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from safectrl import progress
from safectrl.experiments.episodes import make_env, normalise_records
from safectrl.experiments.results import EPISODE_COLUMNS, episodes_frame, task_label
from safectrl.io import atomic_path, atomic_write_text


def task_sha256(task: str) -> str:
    """The sha256 of a task file's bytes (``task``: a built-in name or a path)."""
    from safectrl import tasks

    return hashlib.sha256(tasks.resolve(task).read_bytes()).hexdigest()


def _key(payload: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def shared_dir(spec: Any, stage: str, payload: dict[str, Any]) -> Path:
    return Path(spec.root) / "_shared" / task_label(spec.task) / f"seed={spec.seed}" / f"{stage}-{_key(payload)}"


# ---------------------------------------------------------------------------------------------
# The guiding policy


def guide_config(spec: Any) -> Any:
    """The guiding policy's SAC: the budget's ``guide_steps`` and network width."""
    from safectrl.rl.sac import SACConfig

    b = spec.budget
    return SACConfig(seed=spec.seed, total_steps=b.guide_steps, hidden_sizes=(b.hidden, b.hidden),
                     learning_starts=min(1000, b.guide_steps // 10), buffer_size=b.guide_steps)


def guide_cap(spec: Any) -> int | None:
    """The guiding policy's training-episode cap: ``guide_horizon``, else ``train_horizon``."""
    b = spec.budget
    return b.guide_horizon if b.guide_horizon is not None else b.train_horizon


def guide_payload(spec: Any, cfg: Any = None) -> dict[str, Any]:
    """What the guiding policy depends on (its cache key): the task file's content, embodiment,
    reward, SAC config and, when the budget caps its training episodes, that cap (the task's
    own horizon otherwise)."""
    payload = {"stage": "guide", "task_sha256": task_sha256(spec.task), "embodiment": spec.embodiment,
               "reward_mode": spec.reward_mode,
               "config": dataclasses.asdict(cfg if cfg is not None else guide_config(spec))}
    cap = guide_cap(spec)
    if cap is not None:
        payload["train_horizon"] = cap
    return payload


def guiding_run(spec: Any) -> Any:
    """The guiding policy's SAC run (a :class:`~safectrl.rl.common.TrainResult`: its actor and
    critics), cached per task and seed.

    The stage's own episodes (phase ``pretrain``, method ``guide``) and its wall time are written
    to its shared folder, whichever run computed it; every run that uses it gets the same networks."""
    from safectrl.rl import sac

    cfg = guide_config(spec)
    folder = shared_dir(spec, "guide", guide_payload(spec, cfg))
    with _locked(folder):
        done = (folder / "DONE").is_file()
        cfg = dataclasses.replace(cfg, checkpoint_path=str(folder / "checkpoint.pt"))
        with progress.stage("guide"):
            result = sac.train(lambda: make_env(spec, randomize_target=True, training=True,
                                                horizon=guide_cap(spec)), cfg)
        if not done:
            rows = [{k: v for k, v in r.items() if k in EPISODE_COLUMNS}
                    for r in normalise_records(result.records, "pretrain")]
            frame = episodes_frame(rows, task=task_label(spec.task), method="guide", seed=spec.seed)
            with atomic_path(folder / "episodes.parquet") as tmp:
                frame.to_parquet(tmp, index=False)
            atomic_write_text(folder / "DONE", json.dumps({"episodes": len(result.records),
                                                           "seconds": result.wall_time}))
    return result


def guiding_policy(spec: Any) -> Any:
    """The guiding policy's actor (``act(obs, deterministic)``); see :func:`guiding_run`."""
    return guiding_run(spec).policy


def guide_transitions(spec: Any, policy: Any) -> Any:
    """The guiding policy's exploration (random targets, a little action noise): the data the
    critic and the safety layer learn from."""
    from safectrl import tasks
    from safectrl.critic.model import explore

    rng = np.random.default_rng(spec.seed + 17)

    def noisy(obs: np.ndarray) -> np.ndarray:
        a = policy.act(obs, deterministic=False)
        return np.clip(a + rng.normal(0.0, 0.2, a.shape), -1.0, 1.0)

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    return explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment, policy=noisy)


# ---------------------------------------------------------------------------------------------
# The critic


def critic_config(spec: Any) -> Any:
    """The critic's training config: the library's defaults, the run's seed and update budget."""
    from safectrl.critic.model import CriticConfig

    return CriticConfig(seed=spec.seed, updates=spec.budget.critic_updates)


def critic_payload(spec: Any, cfg: Any) -> dict[str, Any]:
    """What the shared critic depends on (its cache key): the exploration budget, the critic's
    config, and everything the guiding policy that explores depends on."""
    return {"stage": "critic", "embodiment": spec.embodiment, "steps": spec.budget.critic_steps,
            "guide": guide_payload(spec), "config": json.loads(cfg.to_json())}


def shared_critic(spec: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """The constraint critic learned from the guiding policy's transitions (cached), and those
    transitions (the safety layer's and Recovery RL's logged data)."""
    from safectrl.critic.model import load_critic, save_critic, train_critic

    policy = guiding_policy(spec)
    cfg = critic_config(spec)
    folder = shared_dir(spec, "critic", critic_payload(spec, cfg))
    with _locked(folder):
        path = folder / "critic.pt"
        data_path = folder / "transitions.npz"
        if path.is_file() and data_path.is_file():
            critic = load_critic(path)
            data = dict(np.load(data_path))
        else:
            t0 = time.perf_counter()
            transitions = guide_transitions(spec, policy)
            critic, _ = train_critic(transitions, spec.task, cfg)
            save_critic(critic, path)
            data = {k: getattr(transitions, k) for k in ("p", "a", "p_next", "c", "done")}
            with atomic_path(data_path) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, **data)
            atomic_write_text(folder / "DONE", json.dumps({"seconds": time.perf_counter() - t0,
                                                           "transitions": len(transitions)}))
    return critic, data


STAGES = ("guide", "critic")
"""The shared stages a catalogue entry may need."""

__all__ = ["STAGES", "critic_config", "critic_payload", "guide_cap", "guide_config", "guide_payload",
           "guide_transitions", "guiding_policy", "guiding_run", "shared_critic", "shared_dir", "task_sha256"]
