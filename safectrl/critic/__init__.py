"""The constraint critic G(p): its network (:mod:`~safectrl.critic.network`), data and MSBE
training (:mod:`~safectrl.critic.model`), its CasADi / generated-C export
(:mod:`~safectrl.critic.export`) and its geometry score and figures (:mod:`~safectrl.critic.plots`)."""

from safectrl.critic.export import (
    CompilerWarning, casadi_expression, critic_hash, default_cache_dir, find_compiler, to_casadi,
)
from safectrl.critic.model import (
    DEFAULT_STEPS, RandomWalkExplorer, TrainReport, Transitions, bellman_target, explore, load_critic, make_critic,
    save_critic, train_critic, train_for_task,
)
from safectrl.critic.network import ACTIVATIONS, ConstraintCritic, CriticConfig
from safectrl.critic.plots import GeometryScore, geometry_score, plot_heatmap, plot_point_cloud, workspace_grid

__all__ = ["ACTIVATIONS", "CriticConfig", "ConstraintCritic", "Transitions", "RandomWalkExplorer", "GeometryScore",
           "TrainReport", "CompilerWarning", "make_critic", "explore", "bellman_target", "train_critic",
           "geometry_score", "workspace_grid", "to_casadi", "casadi_expression", "critic_hash", "find_compiler",
           "default_cache_dir", "save_critic", "load_critic", "train_for_task", "plot_heatmap", "plot_point_cloud",
           "DEFAULT_STEPS"]
