"""Defaults that more than one layer uses, each in one place with the measurement that chose it."""

from __future__ import annotations

FILTER_XI = 0.1
"""The learned critic's risk threshold wherever a method uses it: SER's projection reshapes an
action where ``G(p) > xi``, ``mpc_critic`` keeps ``G(p_k) <= xi``, and the report draws the level
set ``G = xi`` at a run's recorded ``settings.xi``. One default, chosen by this measurement on
circumnavigation (quick budget, seed 0, 6,000 SER behaviour steps, a guiding policy that pushes
into the constraint): at xi 0.25 (the critic's own geometric best,
:class:`~safectrl.critic.model.CriticConfig`) 6 violations with the tangent projection and 14
with the half-space one; at xi 0.1, 0 and 0. As a filter over a policy, a wider band than the
geometric fit is needed. ``mpc_critic`` ran at 0.25 before this default was shared; measured at
both (circumnavigation, seed 0, guide 20,000 SAC steps on 600-step episodes, the critic's default
exploration and updates, horizon 20, 10 episodes of 600 steps): 10 of 10 reached the target with
0 violations at either, the closest approach 0.020 task units at 0.1 and 0.011 at 0.25."""

__all__ = ["FILTER_XI"]
