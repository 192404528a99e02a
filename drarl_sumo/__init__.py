"""drarl-sumo: disengagement-reason-augmented reinforcement learning on SUMO.

Import layers (one way only): ``cases``/``mcap_io`` <- ``sim`` <- ``envs``/``scenarios``
<- ``reasoning``/``rl`` <- ``service``/``experiments`` <- ``cli``.
"""

from drarl_sumo.errors import CaseFormatError, ConfigError, DrarlError, SimError

__version__ = "0.1.0"
__all__ = ["CaseFormatError", "ConfigError", "DrarlError", "SimError", "__version__"]
