"""The shared pretraining stages: the guiding policy (SAC on randomised targets, constraints
ignored, paper IV-A) and the constraint critic learned from its transitions.

Each stage is computed once per task, seed and everything it depends on (its cache key, the task
file's content hash among them), sealed and verified as a run is, and reused by every method that
needs it (the catalogue entry's ``stages``). Three modules hold them:

- :mod:`~safectrl.experiments.stage_store`: a stage's key, folder, lock, seal and verification,
  setting a damaged one aside, and every stage's state (``safectrl status``);
- :mod:`~safectrl.experiments.guide_stage`: the guiding policy, trained in seed batches;
- :mod:`~safectrl.experiments.critic_stage`: the critic and the transitions it learns from.

This module answers for the stages together (:func:`stages_ready`, :func:`stages_sealed`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from safectrl.experiments.critic_stage import critic_config, critic_payload
from safectrl.experiments.guide_stage import guide_payload
from safectrl.experiments.stage_store import STAGE_FILES, shared_dir, verify_stage

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec


def stages_ready(spec: RunSpec, stages: Any = ("guide", "critic")) -> bool:
    """Whether ``spec``'s shared ``stages`` have been computed (their folders hold a ``DONE`` and the
    files a run reads): a cheap look, no verification (the run verifies when it reads them), used to
    start a run that would otherwise wait for another's stage training."""
    payloads = {"guide": lambda: guide_payload(spec), "critic": lambda: critic_payload(spec, critic_config(spec))}
    folders = [shared_dir(spec, stage, payloads[stage]()) for stage in stages]
    return all((f / "DONE").is_file() and all((f / name).is_file() for name in STAGE_FILES[stage])
               for f, stage in zip(folders, stages))  # a published copy (without its checkpoint) is not ready


def stages_sealed(spec: RunSpec, stages: Any = ("guide", "critic")) -> bool:
    """Whether ``spec``'s shared ``stages`` are sealed and verify (:func:`verify_stage`): reading
    them then computes nothing (a stage that is not would be computed, or recomputed, by the run
    that reads it)."""
    payloads = {"guide": lambda: guide_payload(spec), "critic": lambda: critic_payload(spec, critic_config(spec))}
    return all(verify_stage(shared_dir(spec, stage, payloads[stage]())).state == "sealed" for stage in stages)


__all__ = ["stages_ready", "stages_sealed"]
