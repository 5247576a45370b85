"""The constraint critic G(p): its model, data and MSBE training (:mod:`~safectrl.critic.model`),
its CasADi / generated-C export (:mod:`~safectrl.critic.export`) and its geometry score and
figures (:mod:`~safectrl.critic.plots`)."""

from safectrl.critic.model import (
    ACTIVATIONS, CriticConfig, ConstraintCritic, Transitions, RandomWalkExplorer, GeometryScore,
    TrainReport, CompilerWarning, make_critic, explore, bellman_target, train_critic,
    geometry_score, workspace_grid, to_casadi, casadi_expression, critic_hash, find_compiler,
    default_cache_dir, save_critic, load_critic, train_for_task, plot_heatmap, plot_point_cloud,
    DEFAULT_STEPS,
)

__all__ = ['ACTIVATIONS', 'CriticConfig', 'ConstraintCritic', 'Transitions', 'RandomWalkExplorer', 'GeometryScore', 'TrainReport', 'CompilerWarning', 'make_critic', 'explore', 'bellman_target', 'train_critic', 'geometry_score', 'workspace_grid', 'to_casadi', 'casadi_expression', 'critic_hash', 'find_compiler', 'default_cache_dir', 'save_critic', 'load_critic', 'train_for_task', 'plot_heatmap', 'plot_point_cloud', 'DEFAULT_STEPS']
