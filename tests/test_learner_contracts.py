"""What every learner promises, each promise tested once over all the learners it binds (as
stable-baselines3 tests determinism once over its algorithms):

- the same seed gives the same numbers and weights, another seed other weights: SAC (UN), RP,
  PPO, PPO-Lag, CPO, Recovery RL and every SER variant;
- a seed-batched run stopped in the middle of its seeds' episodes, after a checkpoint, resumes
  to the numbers of an uninterrupted one: the SAC family's loops (SAC, RP, SER's variants,
  Recovery RL's two task actions), which checkpoint mid-episode and replay the episode in
  progress from its reset. (PPO, PPO-Lag and CPO checkpoint after an update and draw the episode
  in progress again; their resume is ``test_rl.py``'s: a finished run reloads, a longer one
  continues.)

Each learner is a case: how to train it, and which of its numbers and networks must repeat.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium
import pytest
import torch

from safectrl.critic import Transitions
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.experiments.episodes import EpisodeMetrics
from safectrl.rl import ALGORITHMS, batched_ser, cpo, ppo, ppo_lag, recovery, sac, ser
from safectrl.rl.batched_sac import train_batched as sac_batched
from safectrl.rl.common import load_checkpoint
from tests.test_recovery import offline_data, small_config, total, with_horizon
from tests.test_rl import short_env
from tests.test_ser import RISK, cloned_guide
from tests.test_ser import env_fn as ser_env_fn
from tests.test_ser import short_config as ser_config

torch.set_num_threads(1)


def network_weights(modules: dict[str, torch.nn.Module]) -> dict[str, torch.Tensor]:
    return {f"{m}.{k}": v.clone() for m, mod in modules.items() for k, v in mod.state_dict().items()}


def offline_subset() -> Transitions:
    """The first 8,000 transitions of the shared offline exploration (Recovery RL's data)."""
    d = offline_data()
    return Transitions(d.p[:8000], d.a[:8000], d.p_next[:8000], d.c[:8000], d.done[:8000])


# ---------------------------------------------------------------------------------------------
# Determinism: same seed, same numbers


@dataclass(frozen=True)
class Determinism:
    """How one learner is checked for determinism."""

    make: Callable[[], Callable[[int], Any]]
    """Builds what the runs share (a guide, data) and returns ``seed -> result``."""
    numbers: Callable[[Any], list[Any]]
    """What must repeat, besides the weights (returns, costs, losses, evaluations)."""
    weights: Callable[[Any], dict[str, torch.Tensor]]
    episodes: Callable[[int], bool]
    """A check of the number of episodes the short run has."""
    seeds: tuple[int, int] = (0, 1)
    """The seed run twice, and another one."""
    differ: tuple[str, ...] = ()
    """Weights another seed must change (empty: not every weight may be the same)."""


SMALL = {
    "sac": sac.SACConfig(total_steps=300, learning_starts=100, batch_size=32, hidden_sizes=(32, 32)),
    "rp": sac.RPConfig(total_steps=300, learning_starts=100, batch_size=32, hidden_sizes=(32, 32)),
    "ppo": ppo.PPOConfig(total_steps=384, n_steps=128, batch_size=32, n_epochs=3, hidden_sizes=(32, 32)),
    "ppo_lag": ppo_lag.PPOLagConfig(total_steps=384, n_steps=128, batch_size=32, n_epochs=3, hidden_sizes=(32, 32),
                                    cost_limit=1.0),
    "cpo": cpo.CPOConfig(total_steps=384, n_steps=128, value_epochs=3, hidden_sizes=(32, 32), cost_limit=1.0),
}
"""The learners of :data:`safectrl.rl.ALGORITHMS`, small, on ``test_rl.py``'s short circumnavigation."""


def _algorithm(name: str) -> Determinism:
    train, cfg = ALGORITHMS[name][0], SMALL[name]
    return Determinism(make=lambda: lambda seed: train(short_env, dataclasses.replace(cfg, seed=seed)),
                       numbers=lambda r: [[e["return"] for e in r.records], [e["cost"] for e in r.records]],
                       weights=lambda r: network_weights(r.modules), episodes=lambda n: n >= 3)


def _recovery() -> Callable[[int], Any]:
    data = offline_subset()

    def env_fn() -> SafeCtrlEnv:
        return SafeCtrlEnv(with_horizon(100), randomize_target=True)

    return lambda seed: recovery.train(env_fn, small_config(total_steps=300, pretrain_updates=100, seed=seed),
                                       offline=data)


def _ser(fields: dict[str, Any]) -> Callable[[int], Any]:
    guide = cloned_guide()
    return lambda seed: ser.train(ser_env_fn, ser_config(seed=seed, steps=300, **fields), guide=guide, risk=RISK)


SER_VARIANTS = [dict(behaviour="guide"), dict(behaviour="policy"), dict(behaviour="schedule", schedule_steps=200),
                dict(behaviour="policy", init="guide", pull_weight=5.0), dict(behaviour="schedule", pull_weight=1.0)]

DETERMINISM: dict[str, Determinism] = {
    **{name: _algorithm(name) for name in SMALL},
    "recovery": Determinism(
        make=_recovery, episodes=lambda n: n == 3,
        numbers=lambda r: [[e["return"] for e in r.records], [e["interventions"] for e in r.records],
                           r.online_losses.tolist()],
        weights=lambda r: network_weights(r.train.modules), differ=("safety_critic.net.0.weight", "actor.mu.weight")),
    **{"ser-" + "-".join(f"{k}={v}" for k, v in fields.items()): Determinism(
        make=lambda fields=fields: _ser(fields), seeds=(3, 4), episodes=lambda n: n >= 1,
        numbers=lambda r: [[e["return"] for e in r.records], r.evaluations],
        weights=lambda r: network_weights({"policy": r.policy}), differ=("policy.mu.weight",))
       for fields in SER_VARIANTS},
}


@pytest.mark.parametrize("name", list(DETERMINISM))
def test_the_same_seed_gives_the_same_numbers_and_weights_and_another_seed_other_weights(name: str) -> None:
    case = DETERMINISM[name]
    run = case.make()
    seed, other = case.seeds
    a, b = run(seed), run(seed)
    assert case.episodes(len(a.records)), len(a.records)
    assert case.numbers(a) == case.numbers(b)
    wa, wb = case.weights(a), case.weights(b)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    wc = case.weights(run(other))
    if case.differ:
        for key in case.differ:
            assert not torch.equal(wa[key], wc[key]), f"another seed, the same {key}"
    else:
        assert not all(torch.equal(wa[k], wc[k]) for k in wa), "another seed, the same weights"


# ---------------------------------------------------------------------------------------------
# Resume: a batch stopped mid-episode gives the uninterrupted batch's numbers


class _Stop(Exception):
    pass


class Stopping(EpisodeMetrics):
    """The runner's wrapper of a learner's environment, which raises at its ``stop_at``-th step."""

    def __init__(self, env: gymnasium.Env, stop_at: int | None) -> None:
        super().__init__(env)
        self.n, self.stop_at = 0, stop_at

    def step(self, action: Any) -> Any:
        self.n += 1
        if self.n == self.stop_at:
            raise _Stop
        return super().step(action)


CAPS, SEEDS = (97, 131), [0, 1]
"""Each seed's episodes capped at its own length, so that the checkpoint at step 500 falls inside
episodes of different ages; the seeds of every batch."""


def capped_envs(stop_at: int | None = None) -> list[Stopping]:
    return [Stopping(gymnasium.wrappers.TimeLimit(SafeCtrlEnv("circumnavigation"), max_episode_steps=c), stop_at)
            for c in CAPS]


def stop_late(i: int, record: dict) -> None:
    if record["step"] > 560:
        raise _Stop  # after the checkpoint at step 500, which is inside both seeds' episodes


class SACBatch:
    """SAC's (or RP's) seed-batched loop; stopped by the batch's callback."""

    algo, modules, stops_in_env = "sac-batched-2", ("actor", "qf"), False

    def __init__(self, config: type = sac.SACConfig) -> None:
        self.config_class = config

    def config(self) -> Any:
        return self.config_class(total_steps=700, learning_starts=100, hidden_sizes=(16, 16), batch_size=32)

    def with_checkpoint(self, cfg: Any, path: Any) -> Any:
        return dataclasses.replace(cfg, checkpoint_path=str(path), checkpoint_every=250)

    def train(self, envs: list, cfg: Any, callback: Any = None) -> list:
        return sac_batched([lambda e=e: e for e in envs], cfg, SEEDS, callback=callback)

    def keyed(self, cfg: Any) -> Any:
        return cfg  # the checkpoint's config is the run's

    def numbers(self, r: Any) -> list:
        return [(e["return"], e["length"], e["step"]) for e in r.records]

    def networks(self, r: Any) -> dict[str, torch.nn.Module]:
        return r.modules

    def check_state(self, state: dict) -> None:
        pass

    def check_runs(self, whole: list, resumed: list, state: dict) -> None:
        pass

    def check_refusals(self, cfg: Any, tmp_path: Any) -> None:
        pass


class SERBatch(SACBatch):
    """SER's seed-batched loop (the guide's noise, the schedule's draws and the reshaped flags are
    in the checkpoint); a checkpoint of other settings is refused."""

    algo, modules = batched_ser.CHECKPOINT, ("actor", "qf", "qf_target")

    def __init__(self, fields: dict[str, Any]) -> None:
        self.fields = fields
        self.guide: Any = None

    def config(self) -> Any:
        self.guide = cloned_guide()
        return ser_config(steps=700, **self.fields)

    def with_checkpoint(self, cfg: Any, path: Any) -> Any:
        sac_cfg = dataclasses.replace(cfg.sac, checkpoint_path=str(path), checkpoint_every=250)
        return dataclasses.replace(cfg, sac=sac_cfg)

    def train(self, envs: list, cfg: Any, callback: Any = None) -> list:
        return batched_ser.train_batched([lambda e=e: e for e in envs], cfg, SEEDS, guides=[self.guide] * 2,
                                         risks=[RISK] * 2, callback=callback)

    def keyed(self, cfg: Any) -> Any:
        return None

    def numbers(self, r: Any) -> list:
        return [[(e["return"], e["interventions"], e["length"], e["step"], e["guide_steps"]) for e in r.records],
                r.evaluations]

    def networks(self, r: Any) -> dict[str, torch.nn.Module]:
        return r.train.modules

    def check_state(self, state: dict) -> None:
        assert sum(sum(r["interventions"] for r in rs) for rs in state["records"]) > 0, "the projection acted"

    def check_refusals(self, cfg: Any, tmp_path: Any) -> None:
        with pytest.raises(ConfigError, match="xi"):
            self.train(capped_envs(), dataclasses.replace(cfg, xi=0.0))


class RecoveryBatch(SACBatch):
    """Recovery RL's seed-batched loop: each seed's Q_risk, its store and the switch's counts are
    in the checkpoint, and the episode in progress is replayed without learning from it twice;
    stopped by an environment (its loop takes no callback). A checkpoint made with another switch
    threshold, or a plain SAC batch's, is refused."""

    modules, stops_in_env = ("actor", "qf", "safety_critic", "safety_critic_target"), True

    def __init__(self, task_action: str) -> None:
        self.task_action = task_action

    def config(self) -> Any:
        cfg = small_config(total_steps=700, pretrain_updates=100, task_action=self.task_action)
        return dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, learning_starts=100))

    def with_checkpoint(self, cfg: Any, path: Any) -> Any:
        sac_cfg = dataclasses.replace(cfg.sac, checkpoint_path=str(path), checkpoint_every=250)
        return dataclasses.replace(cfg, sac=sac_cfg)

    def train(self, envs: list, cfg: Any, callback: Any = None) -> list:
        data = offline_subset()
        return recovery.train_batched([lambda e=e: e for e in envs], cfg, SEEDS, offlines=[data, data])

    def keyed(self, cfg: Any) -> Any:
        return None

    def numbers(self, r: Any) -> list:
        return [[(e["return"], e["length"], e["interventions"]) for e in r.records], r.pretrain_losses.tolist(),
                r.online_losses.tolist(), r.online.a.tolist(), r.online.p_next.tolist()]

    def networks(self, r: Any) -> dict[str, torch.nn.Module]:
        return r.train.modules

    def check_state(self, state: dict) -> None:
        assert all(len(s["executed"]) > 0 for s in state["env_states"])

    def check_runs(self, whole: list, resumed: list, state: dict) -> None:
        assert all(y.wall_time > state["wall_time"] for y in resumed)  # every segment's time, not the last one's
        assert all(total(x.records, "interventions") > 0 for x in whole)

    def check_refusals(self, cfg: Any, tmp_path: Any) -> None:
        with pytest.raises(ConfigError, match="eps_risk"):
            self.train(capped_envs(), dataclasses.replace(cfg, eps_risk=0.3))
        plain = tmp_path / "plain.pt"  # a plain SAC batch's checkpoint (no Q_risk in it) is refused by name
        sac_batched([lambda e=e: e for e in capped_envs()],
                    dataclasses.replace(cfg.sac, total_steps=120, checkpoint_path=str(plain)), SEEDS)
        with pytest.raises(ConfigError, match="without Recovery RL's state"):
            self.train(capped_envs(), dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac,
                                                                                       checkpoint_path=str(plain))))


RESUME = {
    "sac": SACBatch(),
    "rp": SACBatch(sac.RPConfig),
    "ser-default": SERBatch(dict(behaviour="policy", init="guide", pull_weight=5.0)),
    "ser-schedule": SERBatch(dict(behaviour="schedule", schedule_steps=1000)),
    "recovery-proposed": RecoveryBatch("proposed"),
    "recovery-executed": RecoveryBatch("executed"),
}


@pytest.mark.parametrize("name", list(RESUME))
def test_a_batch_stopped_mid_episode_resumes_to_the_same_numbers(name: str, tmp_path) -> None:
    """A checkpoint taken in the middle of the seeds' episodes, a stop after it and a resume from
    it give every record, wrapper row, loss and weight of the uninterrupted batch: the episodes in
    progress are replayed from their reset, the wrapper's finished rows restored."""
    case = RESUME[name]
    cfg = case.config()
    first = capped_envs()
    whole = case.train(first, cfg)
    path = tmp_path / "batch.pt"
    resumable = case.with_checkpoint(cfg, path)
    with pytest.raises(_Stop):
        if case.stops_in_env:
            case.train(capped_envs(stop_at=560), resumable)
        else:
            case.train(capped_envs(), resumable, callback=stop_late)
    _, state = load_checkpoint(path, case.algo, case.keyed(resumable))
    assert state["step"] == 500 and all(len(flags) > 0 for _, flags in state["current"])
    case.check_state(state)
    again = capped_envs()
    resumed = case.train(again, resumable)
    case.check_runs(whole, resumed, state)
    for x, y, ex, ey in zip(whole, resumed, first, again):
        assert x.records and case.numbers(x) == case.numbers(y)
        assert ex.min_distances == ey.min_distances and ex.stalls == ey.stalls
        for module in case.modules:
            for (key, a), b in zip(case.networks(x)[module].state_dict().items(),
                                   case.networks(y)[module].state_dict().values()):
                assert torch.equal(a, b), f"{module}.{key}"
    case.check_refusals(resumable, tmp_path)
