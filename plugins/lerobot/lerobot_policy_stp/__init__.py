"""LeRobot policy types on STP encoders: ``act_stp`` and ``diffusion_stp``.

LeRobot imports this package at start-up (its distribution name starts with
``lerobot_policy_``), which registers the two config types; ``get_policy_class`` and
``make_pre_post_processors`` then find ``modeling_*`` / ``processor_*`` next to them.
"""

from .configuration_act_stp import ACTSTPConfig
from .configuration_diffusion_stp import DiffusionSTPConfig

__all__ = ["ACTSTPConfig", "DiffusionSTPConfig", "__version__"]
__version__ = "0.1.0"
