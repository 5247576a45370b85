"""The critic stage: the constraint critic learned from an exploration of the task (the guiding
policy's, :func:`guide_transitions`, or the random walk's), trained once per task, seed and
everything it depends on (:func:`critic_payload`) and kept with those transitions (the safety
layer's and Recovery RL's logged data) in a stage folder of
:mod:`~safectrl.experiments.stage_store`. A critic stage that does not load is set aside and
trained again.

The exploration's episodes (phase ``pretrain``, method ``critic_exploration``: one row per
exploration episode, the last one cut by ``budget.critic_steps``, so that their lengths sum to
it) are written beside the critic as ``episodes.parquet``, as the guide's are: what the report's
pretraining table charges the methods that stand on the critic. The file is not among the
stage's required files (:data:`~safectrl.experiments.stage_store.STAGE_FILES`) and not in its
key: a stage sealed before the exploration was recorded is reused as it is, and the report says
"not recorded" for it."""

from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from safectrl.errors import ModelError
from safectrl.experiments.episodes import normalise_records
from safectrl.experiments.guide_stage import guide_payload, guiding_policy
from safectrl.experiments.stage_store import (
    STAGE_EPISODES, locked, prepare, seal, set_aside, shared_dir, stage_choices, task_sha256,
)
from safectrl.io import atomic_path
from safectrl.store.results import EPISODE_COLUMNS, episodes_frame, task_label

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec

TRANSITION_KEYS = ("p", "a", "p_next", "c", "done")
"""The arrays of the critic stage's ``transitions.npz``."""


def guide_transitions(spec: RunSpec, policy: Any, episodes: list[dict[str, Any]] | None = None) -> Any:
    """The guiding policy's exploration (random targets, a little action noise): the data the
    critic and the safety layer learn from. A function of the run's seed alone: the policy's own
    sampling noise comes from torch's global generator, so it is seeded here (inside a fork of it)
    rather than taken in whatever state the process left it (which depended on whether this run
    had just trained the guide, or which seeds' job it was in). ``episodes``: as
    :func:`~safectrl.critic.model.explore`'s, the exploration's episode records appended."""
    from safectrl import tasks
    from safectrl.critic.model import explore

    rng = np.random.default_rng(spec.seed + 17)

    def noisy(obs: np.ndarray) -> np.ndarray:
        a = policy.act(obs, deterministic=False)
        return np.clip(a + rng.normal(0.0, 0.2, a.shape), -1.0, 1.0)

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec.seed + 17)
        return explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment, policy=noisy,
                       episodes=episodes)


def critic_transitions(spec: RunSpec, policy: Any = None, episodes: list[dict[str, Any]] | None = None) -> Any:
    """The exploration the shared critic learns from, by ``budget.critic_explorer``: the guiding
    policy's (:func:`guide_transitions`; ``policy``, or the run's guide when None) or
    :class:`~safectrl.critic.model.RandomWalkExplorer`'s (seeded by the run's seed),
    ``budget.critic_steps`` transitions in the run's embodiment. ``episodes``: as
    :func:`~safectrl.critic.model.explore`'s, the exploration's episode records appended (both
    explorers have episodes: :func:`~safectrl.critic.model.explore` restarts them)."""
    if spec.budget.critic_explorer == "guide":
        return guide_transitions(spec, guiding_policy(spec) if policy is None else policy, episodes)
    from safectrl import tasks
    from safectrl.critic.model import explore

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    return explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment, episodes=episodes)


def critic_config(spec: RunSpec) -> Any:
    """The critic's training config: the library's defaults, the run's seed and update budget."""
    from safectrl.critic.network import CriticConfig

    return CriticConfig(seed=spec.seed, updates=spec.budget.critic_updates)


def critic_payload(spec: RunSpec, cfg: Any) -> dict[str, Any]:
    """What the shared critic depends on (its cache key): the exploration budget, the critic's
    config, and everything the guiding policy that explores depends on."""
    if spec.budget.critic_explorer != "guide":  # no guide explores: the key leaves it out
        return {"stage": "critic", "task_sha256": task_sha256(spec.task), "embodiment": stage_choices(spec)[0],
                "seed": int(spec.seed), "steps": spec.budget.critic_steps, "explorer": spec.budget.critic_explorer,
                "config": json.loads(cfg.to_json())}
    guide = guide_payload(spec)
    return {"stage": "critic", "embodiment": guide["embodiment"], "steps": spec.budget.critic_steps,
            "guide": guide, "config": json.loads(cfg.to_json()),
            "exploration": "seeded"}  # the guide's sampling noise seeded (guide_transitions); before: not


def shared_critic(spec: RunSpec) -> tuple[Any, dict[str, np.ndarray]]:
    """The constraint critic learned from the guiding policy's transitions (cached), and those
    transitions (the safety layer's and Recovery RL's logged data). A critic computed here also
    writes its exploration's episodes (:func:`_write_exploration_episodes`)."""
    from safectrl.critic.model import load_critic, save_critic, train_critic

    # the guide stage is read (and verified) first, as before the random walk existed
    policy = guiding_policy(spec) if spec.budget.critic_explorer == "guide" else None
    cfg = critic_config(spec)
    folder = shared_dir(spec, "critic", critic_payload(spec, cfg))
    with locked(folder):
        path = folder / "critic.pt"
        data_path = folder / "transitions.npz"
        verdict = prepare(folder)
        if verdict is not None:
            try:
                critic, data = load_critic(path), _load_transitions(data_path)
            except (ModelError, OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                set_aside(folder, f"it does not load ({type(exc).__name__}: {exc})")
            else:
                seal(folder, {}, verdict)
                return critic, data
        t0 = time.perf_counter()
        episodes: list[dict[str, Any]] = []
        transitions = critic_transitions(spec, policy, episodes)
        critic, _ = train_critic(transitions, spec.task, cfg)
        save_critic(critic, path)
        data = {k: getattr(transitions, k) for k in TRANSITION_KEYS}
        with atomic_path(data_path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **data)
        _write_exploration_episodes(folder, spec, episodes)
        seal(folder, {"seconds": time.perf_counter() - t0, "transitions": len(transitions),
                      "episodes": len(episodes)})
    return critic, data


def _write_exploration_episodes(folder: Path, spec: RunSpec, records: list[dict[str, Any]]) -> None:
    """The exploration's episodes as the stage's ``episodes.parquet`` (atomically, as the guide's):
    phase ``pretrain``, method :data:`~safectrl.experiments.stage_store.STAGE_EPISODES`'s
    ``critic_exploration``."""
    rows = [{k: v for k, v in r.items() if k in EPISODE_COLUMNS} for r in normalise_records(records, "pretrain")]
    frame = episodes_frame(rows, task=task_label(spec.task), method=STAGE_EPISODES["critic"], seed=spec.seed)
    with atomic_path(folder / "episodes.parquet") as tmp:
        frame.to_parquet(tmp, index=False)


def _load_transitions(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        missing = [k for k in TRANSITION_KEYS if k not in npz.files]
        if missing:
            raise ValueError(f"{path.name} lacks the arrays {missing}")
        return {k: npz[k] for k in TRANSITION_KEYS}
