"""The constraint critic's network ``G_phi(p)`` and how it is built (:class:`CriticConfig`): an
MLP of the tool-tip position with a sigmoid output in ``[0, 1]``, its input mapped from the
task's workspace box. Training and data live in :mod:`~safectrl.critic.model`, the CasADi export
in :mod:`~safectrl.critic.export`; both build on this module.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import torch

from safectrl.errors import ConfigError
from safectrl.validation import POSITIVE, Checked, in_range

Activation = Literal["tanh", "relu", "softplus", "elu", "silu"]
ACTIVATIONS = get_args(Activation)


@dataclass(frozen=True)
class CriticConfig(Checked):
    """How the critic is built and trained (defaults chosen by measurement; see the docs)."""

    hidden: tuple[int, ...] = field(default=(32, 32), metadata=in_range(1, min_items=1))
    """Hidden layer widths of the MLP ``G_phi``."""
    activation: Activation = "tanh"
    """Hidden activation: one of ``tanh``, ``relu``, ``softplus``, ``elu``, ``silu``."""
    gamma_c: float = field(default=0.5, metadata=in_range(0.0, 1.0))
    """Discount of the constraint cost, eq. (3). Low, so that ``G`` falls off within a few
    steps of the constraint (measured: 0.8 and 0.9 blur the wall of ``navigation``)."""
    xi: float = field(default=0.25, metadata=in_range(0.0, 1.0))
    """The level of the critic's *geometry score* only (:func:`~safectrl.critic.plots.geometry_score`: how well the set
    ``G > xi`` matches the constraint dilated by one step): with ``gamma_c = 0.5`` and the default
    explorer, 0.25 puts the level set one control step out (measured best of 0.1 to 0.5). Filters
    and MPC do not read it: they use :data:`safectrl.defaults.FILTER_XI` (or a run's setting)."""
    input_scale: float = field(default=3.0, metadata=POSITIVE)
    """The workspace box is mapped to ``[-input_scale, input_scale]`` per axis before the first
    layer (steeper first-layer features: the sharp boundary is learned in fewer updates)."""
    lr: float = field(default=1e-2, metadata=POSITIVE)
    """Initial Adam learning rate."""
    lr_end: float = field(default=1e-4, metadata=POSITIVE)
    """Final learning rate (cosine decay from ``lr`` over the updates)."""
    batch_size: int = field(default=512, metadata=in_range(1))
    """Transitions per gradient step."""
    updates: int = field(default=3000, metadata=in_range(0))
    """Gradient steps."""
    tau: float = field(default=0.02, metadata=in_range(0.0, 1.0))
    """Polyak rate of the target network: ``target <- (1 - tau) target + tau online``."""
    anchor_violations: bool = True
    """Also fit ``G(p_next) = 1`` at the violating next positions of a batch: the value of the
    terminal state itself (eq. (3) counts the cost of the current position, ``t = 0``). It
    gives the otherwise data-free inside of the constraint its value."""
    seed: int = field(default=0, metadata=in_range(0))
    """Seed of the initial weights and of the batch sampling."""

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):  # a JSON or TOML list: the widths as a tuple
            object.__setattr__(self, "hidden", tuple(self.hidden))
        super().__post_init__()

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: str = "<dict>") -> CriticConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown critic config key {unknown[0]!r} (valid: {', '.join(sorted(names))})")
        return cls(**{k: tuple(v) if k == "hidden" else v for k, v in raw.items()})


# ---------------------------------------------------------------------------------------------
# The network


class _Softplus(torch.nn.Module):
    """``log(1 + e^x)`` in its overflow-free form, exactly the formula exported to CasADi
    (torch's own softplus switches to ``x`` above a threshold, a 2e-9 kink)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp(x, min=0) + torch.log1p(torch.exp(-torch.abs(x)))


_TORCH_ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "softplus": _Softplus, "elu": torch.nn.ELU,
                      "silu": torch.nn.SiLU}


class ConstraintCritic(torch.nn.Module):
    """``G(p)`` in ``[0, 1]``: ``critic(p)`` maps ``(N, dim)`` positions to ``(N,)`` values.

    Inputs are mapped from the task's workspace box ``[low, high]`` to ``[-s, s]`` per axis,
    ``s = config.input_scale``.
    """

    def __init__(self, dim: int, low: Any, high: Any, config: CriticConfig | None = None) -> None:
        super().__init__()
        self.config = config or CriticConfig()
        self.dim = int(dim)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != (self.dim,) or high.shape != (self.dim,) or not bool(torch.all(high > low)):
            raise ConfigError(f"workspace box low={low.tolist()}, high={high.tolist()} must be {dim} numbers each, "
                              "low < high")
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("inv_half", 2.0 * self.config.input_scale / (high - low))
        layers: list[torch.nn.Module] = []
        width = self.dim
        for h in self.config.hidden:
            layers += [torch.nn.Linear(width, h), _TORCH_ACTIVATIONS[self.config.activation]()]
            width = h
        layers.append(torch.nn.Linear(width, 1))
        self.net = torch.nn.Sequential(*layers)

    def logits(self, p: torch.Tensor) -> torch.Tensor:
        return self.net((p - self.center) * self.inv_half).squeeze(-1)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(p))

    def linears(self) -> list[torch.nn.Linear]:
        return [m for m in self.net if isinstance(m, torch.nn.Linear)]

    def value_and_grad(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """The risk-function protocol through torch autograd (the slow reference path)."""
        dtype = self.center.dtype
        x = torch.tensor(np.asarray(p, dtype=float).reshape(1, self.dim), dtype=dtype, requires_grad=True)
        g = self(x)
        (grad,) = torch.autograd.grad(g.sum(), x)
        return float(g.item()), grad.numpy().reshape(self.dim).astype(float)

    def evaluate(self, points: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """``G`` at many points (numpy ``(..., dim)`` -> ``(...)``), without gradients."""
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, self.dim)
        out = np.empty(len(flat))
        with torch.no_grad():
            for i in range(0, len(flat), chunk):
                x = torch.as_tensor(flat[i:i + chunk], dtype=self.center.dtype)
                out[i:i + chunk] = self(x).numpy()
        return out.reshape(points.shape[:-1])
