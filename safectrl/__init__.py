"""safectrl: compare safe-control methods for surgical-robot tasks on the same MuJoCo simulations.

``import safectrl`` registers the built-in tasks with gymnasium (cheaply: nothing heavy is
imported until an environment is made)::

    import gymnasium, safectrl
    env = gymnasium.make("safectrl/Circumnavigation-v0")
"""

from __future__ import annotations

from safectrl.errors import ActionError, ConfigError, Interrupted, ModelError, SafeCtrlError, SolverError, TaskError

__version__ = "0.1.0"

BUILTIN_TASKS = {
    "circumnavigation": "safectrl/Circumnavigation-v0",
    "navigation": "safectrl/Navigation-v0",
    "debridement": "safectrl/Debridement-v0",
    "breathing_circumnavigation": "safectrl/BreathingCircumnavigation-v0",  # constraints that move
    "pulsing_debridement": "safectrl/PulsingDebridement-v0",
}


def _register_builtin_envs() -> None:
    import gymnasium

    for name, env_id in BUILTIN_TASKS.items():
        if env_id not in gymnasium.registry:
            # order_enforce off: the env refuses a step before reset itself, with an ActionError
            gymnasium.register(id=env_id, entry_point="safectrl.envs.env:SafeCtrlEnv", kwargs={"task": name},
                               order_enforce=False)


_register_builtin_envs()

__all__ = ["SafeCtrlError", "Interrupted", "TaskError", "ModelError", "ActionError", "SolverError", "ConfigError",
           "BUILTIN_TASKS"]
