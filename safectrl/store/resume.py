"""Checkpoints of seed-batched training while it runs: where they live, how they are keyed, and
how the runner hands one to a job's learner.

A job's batched learner (UN, RP, SER, Recovery RL) and a batch of guides write their learner's checkpoint every
:data:`CHECKPOINT_EVERY` environment steps to ``<root>/_resume/<name>-<key>.pt``
(:func:`checkpoint_file`), the key a hash of what the batch is made for; a rerun of the same
batch resumes from it to the numbers an uninterrupted batch gives; the file is removed once the
batch's results are written, or when the checkpoint itself cannot be used (other settings, an
unreadable file); a crash of anything else keeps it.

    >>> token = BATCH_CHECKPOINT.set(checkpoint_file(root, "navigation-un", configs))  # the runner
    >>> cfg = resumable(cfg)          # a batched method: checkpoint_path and checkpoint_every set
"""

from __future__ import annotations

import contextvars
import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

BATCH_CHECKPOINT: contextvars.ContextVar[Path | None] = contextvars.ContextVar("batch_checkpoint", default=None)
"""Where the seed-batched learner of the job in progress keeps its checkpoint while it trains (set
by the runner for the job, :func:`safectrl.experiments.runner.run_job`; None: no checkpoint)."""

CHECKPOINT_EVERY = 20_000
"""Environment steps between a batched learner's checkpoints: a stop loses at most this many
steps of the batch (and the episodes in progress are replayed on resume, so the numbers are
those of an uninterrupted batch)."""


def checkpoint_file(root: str | Path, name: str, made_for: Any) -> Path:
    """``<root>/_resume/<name>-<key>.pt``, the key the sha256 of ``made_for`` (JSON), its folder
    made."""
    key = hashlib.sha256(json.dumps(made_for, sort_keys=True, default=str).encode()).hexdigest()[:16]
    path = Path(root) / "_resume" / f"{name}-{key}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def resumable(cfg: Any) -> Any:
    """``cfg`` with the job's checkpoint path and period, when the runner gave one (SER's and
    Recovery RL's configs: in the SAC config they hold, ``cfg.sac``)."""
    path = BATCH_CHECKPOINT.get()
    if path is None:
        return cfg
    if not hasattr(cfg, "checkpoint_path"):
        return dataclasses.replace(cfg, sac=resumable(cfg.sac))
    return dataclasses.replace(cfg, checkpoint_path=str(path), checkpoint_every=CHECKPOINT_EVERY)


__all__ = ["BATCH_CHECKPOINT", "CHECKPOINT_EVERY", "checkpoint_file", "resumable"]
