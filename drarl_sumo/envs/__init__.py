"""Gymnasium environments: random traffic (pretraining) and the imagination env (retraining).

Importing this package registers their gymnasium ids, ``drarl/Traffic-v0`` and
``drarl/Imagination-v0`` (:mod:`drarl_sumo.envs.registry`; no SUMO is started, nothing else
happens on import).
"""

from drarl_sumo.envs.registry import IMAGINATION_ID, TRAFFIC_ID, register_envs

register_envs()

__all__ = ["IMAGINATION_ID", "TRAFFIC_ID", "register_envs"]
