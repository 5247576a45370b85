"""Planning a grid: its jobs (the runs of one (task, label) that differ only in seed, trained
together when the method has a batched runner: :func:`group_jobs`), the order a pool starts them
in (:func:`order_jobs`, :func:`next_job`), and the estimate printed before a grid
(:func:`estimate_seconds`, :func:`plan_jobs`) from each method's
:class:`~safectrl.experiments.catalogue.CostModel`."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Collection, Sequence
from typing import Any

from safectrl.errors import ConfigError
from safectrl.experiments.spec import RunSpec
from safectrl.experiments.catalogue import OFF_POLICY, method
from safectrl.experiments.critic_stage import critic_config, critic_payload
from safectrl.experiments.guide_stage import guide_payload


# ---------------------------------------------------------------------------------------------
# Jobs: the seeds of one (task, label)


def job_key(spec: RunSpec) -> tuple[Any, ...]:
    """What the runs of one job share: everything of a RunSpec but its seed."""
    return (str(spec.root), spec.task, spec.label, spec.method, spec.budget, spec.embodiment, spec.reward_mode,
            repr(spec.settings), repr(spec.sweep))


def check_job(specs: Sequence[RunSpec]) -> None:
    """A job is at least one run, of distinct seeds, that differ in nothing else (ConfigError)."""
    if not specs:
        raise ConfigError("a job needs at least one run")
    seeds = [int(s.seed) for s in specs]
    if len(set(seeds)) != len(seeds) or len({job_key(s) for s in specs}) != 1:
        raise ConfigError(f"a job's runs must differ only in seed, each seed once; got {[s.name for s in specs]}: "
                          "group them with group_jobs")


def group_jobs(specs: Sequence[RunSpec], *, batch: bool = True, workers: int = 1,
               complete: Sequence[bool] | None = None) -> list[list[int]]:
    """The jobs of a grid, as lists of indices into ``specs`` (in their order): with ``batch``, the
    runs of a method with a batched runner that differ only in seed form one job; every other run
    is a job of its own, and so is each run marked ``complete`` (it is only checked, not trained).
    While there are fewer jobs to train than ``workers``, the largest is halved (a seed's numbers
    do not depend on the seeds trained beside it, so this changes no table, and two half-batches
    on two cores finish before one whole batch on one)."""
    complete = list(complete) if complete is not None else [False] * len(specs)
    jobs: dict[Any, list[int]] = {}
    for i, spec in enumerate(specs):
        together = batch and not complete[i] and method(spec.method).batched
        jobs.setdefault(job_key(spec) if together else ("one", i), []).append(i)
    out = [j for j in jobs.values() if not complete[j[0]]]
    while len(out) < workers:
        largest = max(out, key=len, default=[])
        if len(largest) < 2:
            break
        k, half = out.index(largest), (len(largest) + 1) // 2
        out[k:k + 1] = [largest[:half], largest[half:]]
    return out + [j for j in jobs.values() if complete[j[0]]]


# ---------------------------------------------------------------------------------------------
# The pre-grid estimate

GUIDE_SECONDS_PER_1K = 5.5
"""The guiding policy's SAC, per 1,000 steps of one seed at 64 wide (scaled with the width as SAC,
a batch of guides as :func:`batch_time`): circumnavigation's paper grid, ten guides of 100,000
steps trained together in 1,872 s (navigation's: 1,790 s)."""
CRITIC_SECONDS_PER_1K = 0.4
"""The critic stage of one seed (the guide's rollouts, the critic's training at the paper
profile's 10,000 updates), per 1,000 of its transitions (``critic_steps``): circumnavigation's
paper grid, 79-82 s a seed for 200,000 (navigation's, under heavier load, 232-249 s)."""
RUN_OVERHEAD_SECONDS = 2.0
"""Set-up of one run (imports, environment, writing its folder)."""
EVAL_SECONDS_PER_STEP = 3e-4
"""One evaluation step (policy, filter, simulator)."""
BATCH_SPEEDUP = 2.92
"""How much faster 10 seeds of SAC train batched than one after another, measured on this machine
by ``python -m safectrl.bench.rl --algos batched --seeds 0 1 2 3 4 5 6 7 8 9`` (10 seeds x 3,000
steps, Pendulum-v1, 64 wide, batch 256, one thread, :class:`~safectrl.rl.batched_sac.StackedAdam`:
102.6 s one after another, 35.1 s batched; ``docs/benchmarks.md``, "Seed-batched SAC")."""
BATCH_SPEEDUP_SEEDS = 10
"""The number of seeds :data:`BATCH_SPEEDUP` was measured at."""


def batch_time(seeds: int) -> float:
    """The training time of a batched job of ``seeds`` seeds, in one-seed runs. Modelled as a part
    shared by the batch (the python loop, one kernel launch per layer) plus a part per seed (its
    environment steps, its share of the arithmetic): ``f + (1 - f) * seeds``, with ``f`` fitted so
    that 10 seeds take ``10 / BATCH_SPEEDUP`` runs (f = 0.73): 1 run for 1 seed, 1.54 for 3 (a
    1.9x gain), 3.4 for 10 (2.92x). Measured at 64 wide on Pendulum only; wider networks (more
    arithmetic per seed) and costlier environments gain less, and beyond 10 seeds it is an
    extrapolation."""
    s = BATCH_SPEEDUP_SEEDS
    shared = (s / BATCH_SPEEDUP - s) / (1 - s)
    return shared + (1 - shared) * max(1, int(seeds))


def estimate_seconds(specs: list[RunSpec], workers: int, *, batch: bool = True,
                     todo: Sequence[Any] | None = None) -> float:
    """A rough wall-time estimate (seconds) of the incomplete runs of ``specs`` (or of ``todo``:
    :func:`plan_jobs`) on ``workers`` parallel workers, from each method's :class:`CostModel` and
    the shared stages they still need (:func:`guide_seconds`, :func:`critic_seconds`; a stage
    computed already is not counted), counted by jobs (:func:`group_jobs`): a batched job's
    training costs :func:`batch_time` one-seed runs, its evaluations one per seed. The jobs share
    the workers (total / workers), but no grid is faster than its longest job."""
    jobs, shared = plan_jobs(specs, workers, batch=batch, todo=todo)
    total = sum(t for _, t in jobs) + sum(t for _, t in shared)
    return max(total / max(1, min(workers, len(jobs))), max((t for _, t in jobs), default=0.0))


def plan_jobs(specs: list[RunSpec], workers: int, *, batch: bool = True, todo: Sequence[Any] | None = None
              ) -> tuple[list[tuple[list[Any], float]], list[tuple[str, float]]]:
    """What :func:`estimate_seconds` counts, itemised: the jobs of the incomplete runs of
    ``specs`` (or of ``todo``, the runs to do when some complete ones will be redone; their specs
    and estimated seconds, longest first) and the shared stages still to compute (a description
    and its estimated seconds). A batch of guides trains every missing guide of the grid's seeds
    (``stage_seeds``), not only those of the runs to do, and is counted so. For planning runs
    into stretches of a known length: a job stopped before it ends keeps only its last checkpoint."""
    from safectrl.store.results import task_label
    from safectrl.experiments.stages import stages_ready

    todo = [s for s in specs if not s.store.complete] if todo is None else list(todo)
    jobs = [[todo[k] for k in job] for job in group_jobs(todo, batch=batch, workers=workers)]
    planned = sorted(((job, job_seconds(job)) for job in jobs), key=lambda j: -j[1])
    groups: dict[tuple[Any, ...], tuple[Any, str, set[int], set[int]]] = {}
    asked: set[tuple[Any, ...]] = set()  # (stage group, seed) whose guide was looked at
    for s in todo:
        stages = method(s.method).stages
        if stages:
            group = stage_group(s)
            _, _, seeds, critics = groups.setdefault(group, (s.budget, task_label(s.task), set(), set()))
            batch_seeds = s.stage_seeds if s.budget.guide_batched else ()
            for k in {int(s.seed), *(int(k) for k in batch_seeds)}:
                if (group, k) not in asked:
                    asked.add((group, k))
                    if not stages_ready(s if k == int(s.seed) else dataclasses.replace(s, seed=k), ("guide",)):
                        seeds.add(k)
            if "critic" in stages and not stages_ready(s, ("critic",)):
                critics.add(int(s.seed))
    shared = []
    for b, task, seeds, critics in groups.values():
        if seeds:
            together = "one batch" if b.guide_batched else "one after another"
            shared.append((f"{task}: guides of seeds {seed_list(seeds)} ({together})", guide_seconds(b, len(seeds))))
        if critics:
            shared.append((f"{task}: critics of seeds {seed_list(critics)}", critic_seconds(b) * len(critics)))
    return planned, shared


REPLAY_ROW_FLOATS = 4
"""A replay buffer's row beyond the two observations and the action: reward, cost and the
terminated and truncated flags (:class:`~safectrl.rl.buffers.ReplayBuffer`, float32)."""


def replay_bytes(spec: RunSpec, steps: int | None = None) -> int:
    """The bytes of the replay buffer a run of ``spec`` fills (0 for a method without one, the
    catalogue's ``replay``): one float32 row of ``2 * observation + action + 4`` per training step
    (``steps``: the guide's, for its stage)."""
    from safectrl import tasks
    from safectrl.envs.env import observation_dim

    if steps is None and not method(spec.method).replay:
        return 0
    task = tasks.load(spec.task)
    width = 2 * observation_dim(task) + task.dim + REPLAY_ROW_FLOATS
    return 4 * width * int(spec.budget.train_steps if steps is None else steps)


def estimate_memory_bytes(specs: list[RunSpec], workers: int, *, batch: bool = True,
                          todo: Sequence[Any] | None = None) -> int:
    """A lower bound of the memory the incomplete runs of ``specs`` (or ``todo``) need at once on
    ``workers`` workers: the replay buffers alone (:func:`replay_bytes`) of the ``workers``
    largest jobs (a batched job holds every seed's), or of the largest batch of guides still to
    train, whichever is more. Networks, environments, the critic's transitions and each
    process's own libraries (some hundred MB) come on top, and are not counted."""
    todo = [s for s in specs if not s.store.complete] if todo is None else list(todo)
    jobs = [[todo[k] for k in job] for job in group_jobs(todo, batch=batch, workers=workers)]
    sizes = sorted((sum(replay_bytes(s) for s in job) for job in jobs), reverse=True)
    from safectrl.experiments.stages import stages_ready

    guides: dict[tuple[Any, ...], tuple[RunSpec, set[int]]] = {}
    for s in todo:
        if "guide" in method(s.method).stages:
            _, missing = guides.setdefault(stage_group(s), (s, set()))
            for k in {int(s.seed), *(int(k) for k in (s.stage_seeds if s.budget.guide_batched else ()))}:
                if k not in missing and not stages_ready(dataclasses.replace(s, seed=k), ("guide",)):
                    missing.add(k)
    largest_guides = max((replay_bytes(s, s.budget.guide_steps) * (len(missing) if s.budget.guide_batched else 1)
                          for s, missing in guides.values() if missing), default=0)
    return max(sum(sizes[:max(1, workers)]), largest_guides)


def seed_list(seeds: Collection[int]) -> str:
    """Seeds as a plan names them: sorted, comma-separated."""
    return ",".join(str(k) for k in sorted(seeds))


def guide_seconds(budget: Any, seeds: int) -> float:
    """The estimated seconds of training ``seeds`` guides of ``budget`` (together when its
    ``guide_batched``, else one after another)."""
    one = GUIDE_SECONDS_PER_1K * max(0.5, (budget.hidden / 64) ** OFF_POLICY) * budget.guide_steps / 1000
    return one * (batch_time(seeds) if budget.guide_batched else max(1, int(seeds)))


def critic_seconds(budget: Any) -> float:
    """The estimated seconds of one seed's critic stage of ``budget``."""
    return CRITIC_SECONDS_PER_1K * budget.critic_steps / 1000


def job_seconds(specs: Sequence[RunSpec]) -> float:
    """The estimated seconds of one job's own work (its training and evaluations; the shared
    stages it may compute are counted apart)."""
    seconds = 0.0
    for s in specs:
        m, b = method(s.method), s.budget
        if m.learns:
            seconds += m.cost.seconds(b.train_steps, b.hidden) * batch_time(len(specs)) / len(specs)
            evals = (b.eval_episodes + b.perturbed_episodes) * b.eval_horizon * (2 if m.unfiltered else 1)
            seconds += EVAL_SECONDS_PER_STEP * evals
        else:  # its cost is per control step, over all its episodes (each at most eval_horizon steps)
            steps = (b.controller_episodes + b.eval_episodes + b.perturbed_episodes) * b.eval_horizon
            seconds += m.cost.seconds(steps, b.hidden)
        seconds += RUN_OVERHEAD_SECONDS
    return seconds


def stage_key(spec: RunSpec) -> tuple[Any, ...]:
    """What the shared stages of a run depend on besides the method: its root, task and seed and
    the critic's cache key (:func:`~safectrl.experiments.stages.critic_payload`, which holds the
    guide's unless a random walk explores, then the guide's is added), so runs with equal keys
    share their guide and critic."""
    payload = critic_payload(spec, critic_config(spec))
    if "guide" not in payload:
        payload = {**payload, "guide": guide_payload(spec)}
    return (str(spec.root), spec.task, int(spec.seed), json.dumps(payload, sort_keys=True))


def stage_group(spec: RunSpec) -> tuple[Any, ...]:
    """The runs whose guides one job trains: a :func:`stage_key` without the seed when the budget
    trains the seeds' guides together (``guide_batched``), else one seed's key."""
    if not spec.budget.guide_batched:
        return stage_key(spec)
    root, task, _, payload = stage_key(dataclasses.replace(spec, seed=0))  # the payload holds the seed too
    return root, task, None, payload


def order_jobs(jobs: Sequence[Sequence[int]], specs: Sequence[RunSpec],
               complete: Sequence[bool] | None = None) -> list[list[int]]:
    """The order in which to start ``jobs`` (lists of indices into ``specs``): first, for each
    distinct :func:`stage_group` whose stages some job needs, the first such job (it computes the
    guides the others wait for: the seeds' guides side by side, or one batch of them), then the
    jobs that need no shared stage, then those that do, each longest first (:func:`job_seconds`),
    jobs with only complete runs last. (The local pool starts a waiting stage user as soon as its
    stages are ready, ahead of shorter jobs: :func:`next_job`.)
    The order changes no number: a run's result depends on its spec alone, and a shared stage is
    the same whichever run computes it. ``complete``: each spec's completeness, if known (else read
    from its store)."""
    jobs = [list(j) for j in jobs]
    done = list(complete) if complete is not None else [s.store.complete for s in specs]
    leaders, seen = [], set()
    for n, job in enumerate(jobs):
        first = specs[job[0]]
        if method(first.method).stages and not done[job[0]] and stage_group(first) not in seen:
            seen.add(stage_group(first))
            leaders.append(n)
    rest = [n for n in range(len(jobs)) if n not in set(leaders)]

    def later(n: int) -> tuple[bool, bool, float]:
        return (all(done[k] for k in jobs[n]), bool(method(specs[jobs[n][0]].method).stages),
                -job_seconds([specs[k] for k in jobs[n]]))

    return [jobs[n] for n in leaders] + [jobs[n] for n in sorted(rest, key=later)]


def next_job(queue: Sequence[int], jobs: Sequence[Sequence[int]], specs: Sequence[RunSpec],
             started: Collection[Any] = ()) -> int:
    """Which queued job (an index into ``jobs``; ``queue`` in :func:`order_jobs`' order) a free
    worker starts: first a job that computes shared stages nobody computes yet (the
    :func:`stage_group` of one of its runs not in ``started``); else the longest job that can start without waiting
    for another's stages (none needed, or computed:
    :func:`~safectrl.experiments.stages.stages_ready`); else the first of the queue (it waits for
    its stages). So a stage user starts as soon as its stages are there, ahead of shorter jobs."""
    from safectrl.experiments.stages import stages_ready

    best, best_seconds = None, -1.0
    for j in queue:
        first = specs[jobs[j][0]]
        needs = method(first.method).stages
        if needs and not all(stages_ready(specs[k], needs) for k in jobs[j]):
            if any(stage_group(specs[k]) not in started for k in jobs[j]):
                return j
            continue
        seconds = job_seconds([specs[k] for k in jobs[j]])
        if seconds > best_seconds:
            best, best_seconds = j, seconds
    return queue[0] if best is None else best


__all__ = ["BATCH_SPEEDUP", "batch_time", "check_job", "critic_seconds", "estimate_memory_bytes", "estimate_seconds",
           "group_jobs", "guide_seconds", "job_key", "job_seconds", "next_job", "order_jobs", "plan_jobs",
           "replay_bytes", "seed_list", "stage_group", "stage_key"]
