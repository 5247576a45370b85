"""The MuJoCo gymnasium environments (:mod:`~safectrl.envs.env`), built from a task by
:mod:`~safectrl.envs.scene` on an embodiment (:mod:`~safectrl.envs.embodiments`: the point, or a
Pinocchio-modelled arm from :mod:`~safectrl.envs.kinematics` and :mod:`~safectrl.envs.mjcf`)."""

from safectrl.envs.env import SafeCtrlEnv, SafetyGymnasiumAdapter, make, register_task
from safectrl.envs.embodiments import PointEmbodiment, RobotEmbodiment

__all__ = ["SafeCtrlEnv", "SafetyGymnasiumAdapter", "register_task", "make", "PointEmbodiment", "RobotEmbodiment"]
