"""Recovery RL's settings (:class:`RecoveryConfig`), in a module of their own because both the
safety critic (:mod:`safectrl.rl.safety_critic`) and the training loop (:mod:`safectrl.rl.recovery`)
read them, and the loop imports the critic."""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from safectrl.rl.sac_core import SACConfig
from safectrl.validation import POSITIVE, Checked, in_range

TaskAction = Literal["proposed", "executed"]
"""What the task policy learns from (:attr:`RecoveryConfig.task_action`)."""
TASK_ACTIONS: tuple[str, ...] = typing.get_args(TaskAction)


@dataclass(frozen=True)
class RecoveryConfig(Checked):
    """Recovery RL on top of SAC."""

    sac: SACConfig = field(default_factory=SACConfig)
    """The task policy's SAC (its ``seed`` and ``total_steps`` are the run's)."""
    gamma_safe: float = field(default=0.8, metadata=in_range(0.0, 1.0))
    """Discount of the constraint cost in ``Q_risk`` (the paper: 0.5 to 0.85)."""
    eps_risk: float = field(default=0.2, metadata=in_range(0.0, 1.0))
    """Switch threshold: the recovery policy acts when ``Q_risk(p, a_task) > eps_risk`` (measured on
    circumnavigation: 0.1 to 0.3 let no blind straight-line episode violate, 0.5 one in 60; the
    paper uses 0.05 to 0.2)."""
    hidden_sizes: tuple[int, ...] = field(default=(64, 64), metadata=in_range(1, min_items=1))
    """Hidden layer widths of ``Q_risk`` (tanh)."""
    input_scale: float = field(default=3.0, metadata=POSITIVE)
    """The workspace box is mapped to ``[-input_scale, input_scale]`` per axis at the input."""
    lr: float = field(default=1e-2, metadata=POSITIVE)
    """Adam step size of ``Q_risk`` in pretraining, cosine-decayed to ``lr / 10``, the online rate."""
    batch_size: int = field(default=256, metadata=in_range(1))
    """Transitions per ``Q_risk`` gradient step."""
    tau: float = field(default=0.01, metadata=in_range(0.0, 1.0, open_lo=True))
    """Polyak rate of ``Q_risk``'s target network."""
    violation_fraction: float = field(default=0.1, metadata=in_range(0.0, 1.0, open_hi=True))
    """Share of each minibatch drawn from the violating transitions (the reference code's
    ``pos_fraction``; 0: uniform). Without it online data, shielded and nearly violation-free,
    wore the risky boundary down until a slow creep into the tumour passed the switch (measured)."""
    pretrain_updates: int = field(default=2000, metadata=in_range(0))
    """Gradient steps on the offline data before SAC starts."""
    offline_steps: int = field(default=60_000, metadata=in_range(1))
    """Exploration steps of the offline data when ``train`` is given none (``critic.explore``)."""
    online_every: int = field(default=4, metadata=in_range(0))
    """During training, one ``Q_risk`` gradient step on offline + online data every this many
    environment steps (0: ``Q_risk`` is frozen after pretraining)."""
    n_directions: int = field(default=16, metadata=in_range(2))
    """Directions of the recovery policy's candidate actions (each at speeds 1 and 1/2, plus zero)."""
    task_action: TaskAction = "proposed"
    """What SAC stores: ``"proposed"`` (the paper) or ``"executed"`` (the recovery action). Measured
    (circumnavigation, 20k steps): proposed, 69 of 111 episodes succeed and the policy alone is
    safe; executed, 9 of 68, and the policy alone runs into the tumour (it leans on the switch)."""
    seed: int = 0
    """Seeds ``Q_risk``'s weights, its minibatches and the default offline exploration."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        super().__post_init__()


__all__ = ["TASK_ACTIONS", "RecoveryConfig", "TaskAction"]
