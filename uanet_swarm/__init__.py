"""uanet-swarm: a PettingZoo simulator of UAV ad-hoc networks and the DVIN planner's world.

Entry points: :func:`parallel_env`, :func:`env` (AEC), :func:`raw_env`,
:func:`network_connectivity` and :func:`fnc_field` (Eqs. 6-7), :class:`World` (batched).
"""

from uanet_swarm.config import EnvConfig
from uanet_swarm.connectivity import DiskLinks, LogDistanceLinks, fnc_field, network_connectivity
from uanet_swarm.core import ACTION_DELTAS, ACTION_NAMES, N_ACTIONS
from uanet_swarm.env import UanetParallelEnv, env, parallel_env, raw_env
from uanet_swarm.gym_env import GYM_ENV_ID, UanetGymEnv  # registers "UanetSwarm-v0"
from uanet_swarm.scenario import Episode, StartsSolvedWarning, generate_episode
from uanet_swarm.world import World

__version__ = "0.1.0"

__all__ = [
    "ACTION_DELTAS",
    "ACTION_NAMES",
    "N_ACTIONS",
    "GYM_ENV_ID",
    "DiskLinks",
    "EnvConfig",
    "Episode",
    "LogDistanceLinks",
    "StartsSolvedWarning",
    "UanetGymEnv",
    "UanetParallelEnv",
    "World",
    "env",
    "fnc_field",
    "generate_episode",
    "network_connectivity",
    "parallel_env",
    "raw_env",
]
