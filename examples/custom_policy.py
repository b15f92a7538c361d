"""Write your own planner, register it, and compare it with the baselines.

A planner is a :class:`policies.Policy`: ``act(observations, infos)`` gets the live agents'
observations (``{"observation": (C, G, G), "action_mask": (9,)}``) and answers one action
in ``0..8`` per live agent (:data:`uanet_swarm.ACTION_DELTAS`). ``compare`` finds it by
``module:Class`` (any importable module) or by a name given to ``register_policy``.

Run from the repository root (the harness imports this file as the module
``custom_policy``)::

    python examples/custom_policy.py --episodes 5
    # or directly
    PYTHONPATH=examples uanet-swarm compare --planners custom_policy:SeekDisconnected,random
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from policies import Policy, register_policy
from policies.base import Actions, Infos, Observations
from uanet_swarm import ACTION_DELTAS

CHANNEL = {"nodes": 1, "goal": 2, "self": 3}  # see uanet_swarm.observation


class SeekDisconnected(Policy):
    """Each agent steps toward the nearest node it cannot reach, over allowed moves only.

    Channel ``nodes`` minus channel ``goal`` (nodes in this agent's component) leaves the
    nodes cut off from it; moving toward the nearest one is a greedy way to bridge a gap.
    With nothing cut off, the agent stays.
    """

    name = "seek-disconnected"

    def act(self, observations: Observations, infos: Infos) -> Actions:
        return {agent: self._move(obs["observation"], obs["action_mask"])
                for agent, obs in observations.items()}

    @staticmethod
    def _move(maps: np.ndarray, mask: np.ndarray) -> int:
        me = np.argwhere(maps[CHANNEL["self"]] > 0)[0]
        cut_off = np.argwhere((maps[CHANNEL["nodes"]] > 0) & (maps[CHANNEL["goal"]] == 0))
        if len(cut_off) == 0:
            return 0
        target = cut_off[np.abs(cut_off - me).max(axis=1).argmin()]  # nearest in moves
        after = me + ACTION_DELTAS  # (9, 2): where each action leads
        distance = np.abs(after - target).max(axis=1).astype(float)
        distance[mask == 0] = np.inf
        return int(distance.argmin())


def main(argv: list[str] | None = None) -> int:
    from uanet_swarm.cli import main as cli

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--planners", default="seek-disconnected,random,greedy")
    args, rest = parser.parse_known_args(argv)
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)  # so the harness can import `custom_policy`
    register_policy("seek-disconnected", "custom_policy:SeekDisconnected")
    return cli(["compare", "--planners", args.planners, "--episodes", str(args.episodes),
                *rest])


if __name__ == "__main__":
    sys.exit(main())
