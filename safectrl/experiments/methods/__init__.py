"""One module per method family, each owning its methods' settings (a frozen dataclass per
method, :mod:`.base` for the convention), its runner and its loader (the final controller
rebuilt from a run folder):

===================  =========================================================
module               methods (settings class)
===================  =========================================================
:mod:`.sac_methods`  un (``UNSettings``), rp (``RPSettings``)
:mod:`.on_policy`    ppo_lag (``PPOLagSettings``), cpo (``CPOSettings``)
:mod:`.rrl`          rrl (``RRLSettings``)
:mod:`.ser`          ser (``SERSettings``)
:mod:`.controllers`  mpc, mpc_critic, cbf, safety_layer (``MPCSettings``, ...)
===================  =========================================================

The catalogue (:data:`safectrl.experiments.catalogue.METHODS`) ties each name to these.
"""

from safectrl.experiments.methods.base import Settings
from safectrl.experiments.methods.controllers import CBFSettings, MPCCriticSettings, MPCSettings, SafetyLayerSettings
from safectrl.experiments.methods.on_policy import CPOSettings, PPOLagSettings
from safectrl.experiments.methods.rrl import RRLSettings
from safectrl.experiments.methods.sac_methods import RPSettings, SACSettings, UNSettings
from safectrl.experiments.methods.ser import SERSettings

__all__ = ["CBFSettings", "CPOSettings", "MPCCriticSettings", "MPCSettings", "PPOLagSettings", "RPSettings",
           "RRLSettings", "SACSettings", "SERSettings", "SafetyLayerSettings", "Settings", "UNSettings"]
