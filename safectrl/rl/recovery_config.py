"""Recovery RL's settings (:class:`RecoveryConfig`), in a module of their own because both the
safety critic (:mod:`safectrl.rl.safety_critic`) and the training loop (:mod:`safectrl.rl.recovery`)
read them, and the loop imports the critic."""

from __future__ import annotations

from dataclasses import dataclass, field

from safectrl.errors import ConfigError
from safectrl.rl.common import check_config
from safectrl.rl.sac_core import SACConfig

TASK_ACTIONS = ("proposed", "executed")


@dataclass(frozen=True)
class RecoveryConfig:
    """Recovery RL on top of SAC."""

    sac: SACConfig = field(default_factory=SACConfig)
    """The task policy's SAC (its ``seed`` and ``total_steps`` are the run's)."""
    gamma_safe: float = 0.8
    """Discount of the constraint cost in ``Q_risk`` (the paper: 0.5 to 0.85)."""
    eps_risk: float = 0.2
    """Switch threshold: the recovery policy acts when ``Q_risk(p, a_task) > eps_risk`` (measured on
    circumnavigation: 0.1 to 0.3 let no blind straight-line episode violate, 0.5 one in 60; the
    paper uses 0.05 to 0.2)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of ``Q_risk`` (tanh)."""
    input_scale: float = 3.0
    """The workspace box is mapped to ``[-input_scale, input_scale]`` per axis at the input."""
    lr: float = 1e-2
    """Adam step size of ``Q_risk`` in pretraining, cosine-decayed to ``lr / 10``, the online rate."""
    batch_size: int = 256
    """Transitions per ``Q_risk`` gradient step."""
    tau: float = 0.01
    """Polyak rate of ``Q_risk``'s target network."""
    violation_fraction: float = 0.1
    """Share of each minibatch drawn from the violating transitions (the reference code's
    ``pos_fraction``; 0: uniform). Without it online data, shielded and nearly violation-free,
    wore the risky boundary down until a slow creep into the tumour passed the switch (measured)."""
    pretrain_updates: int = 2000
    """Gradient steps on the offline data before SAC starts."""
    offline_steps: int = 60_000
    """Exploration steps of the offline data when ``train`` is given none (``critic.explore``)."""
    online_every: int = 4
    """During training, one ``Q_risk`` gradient step on offline + online data every this many
    environment steps (0: ``Q_risk`` is frozen after pretraining)."""
    n_directions: int = 16
    """Directions of the recovery policy's candidate actions (each at speeds 1 and 1/2, plus zero)."""
    task_action: str = "proposed"
    """What SAC stores: ``"proposed"`` (the paper) or ``"executed"`` (the recovery action). Measured
    (circumnavigation, 20k steps): proposed, 69 of 111 episodes succeed and the policy alone is
    safe; executed, 9 of 68, and the policy alone runs into the tumour (it leans on the switch)."""
    seed: int = 0
    """Seeds ``Q_risk``'s weights, its minibatches and the default offline exploration."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if self.task_action not in TASK_ACTIONS:
            raise ConfigError(f"RecoveryConfig.task_action={self.task_action!r}: use one of {TASK_ACTIONS}")
        check_config(self, {
            "gamma_safe": 0.0 <= self.gamma_safe <= 1.0, "eps_risk": 0.0 <= self.eps_risk <= 1.0,
            "hidden_sizes": len(self.hidden_sizes) >= 1 and min(self.hidden_sizes) >= 1,
            "input_scale": self.input_scale > 0, "lr": self.lr > 0, "batch_size": self.batch_size >= 1,
            "tau": 0.0 < self.tau <= 1.0, "violation_fraction": 0.0 <= self.violation_fraction < 1.0,
            "pretrain_updates": self.pretrain_updates >= 0,
            "offline_steps": self.offline_steps >= 1, "online_every": self.online_every >= 0,
            "n_directions": self.n_directions >= 2,
        })


__all__ = ["TASK_ACTIONS", "RecoveryConfig"]
