"""A UAV with a mission of its own, kept in the network by DVIN (Algorithm 1, line 12).

In the paper's running phase an agent stays "or performs its own task" while the swarm is
connected, and DVIN moves it only when the network breaks. ``DVINPolicy(task=...)``
(``dvin-tf[task=...]`` in the registry) does that with any planner as the task. Here the
task is a flight to a goal cell ``--distance`` king moves from the agent's start, on
continuous-mode episodes (success does not end them), played three ways:

- ``mission``: the task alone, blind to the network;
- ``dvin-tf``: the network alone (the agent stays while connected);
- ``dvin-tf + mission``: both, the task while connected, DVIN when not.

Run from the repository root::

    python examples/mission.py --episodes 200   # threshold 0.8, goal 10 moves away
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from baselines.heuristics import grid_distances, step_towards
from policies.base import Actions, Infos, Observations, Policy, WorldPolicy, checked_actions
from policies.dvin import ForecastDVINPolicy
from uanet_swarm import EnvConfig, parallel_env
from uanet_swarm.env import UanetParallelEnv


class Mission(WorldPolicy):
    """Fly each agent to its goal cell along a shortest obstacle-free king path, then stay.

    The goal is a free cell ``distance`` king moves from the agent's start, drawn from
    the episode's seed (the same goals whoever flies the episode)."""

    name = "mission"

    def __init__(self, distance: int = 10):
        self.distance = distance

    def reset(self, env: UanetParallelEnv) -> None:
        super().reset(env)
        world = self.world
        self._free = ~world.obstacles[0]
        rng = np.random.default_rng(self.episode.seed)
        self.goals: dict[str, tuple[int, int]] = {}
        for agent, i in self._index.items():
            dist = grid_distances(self._free, _cell(world.agent_pos[0, i]))
            ring = np.argwhere(dist == self.distance)
            if len(ring) == 0:  # an obstacle pocket: the farthest reachable cells instead
                ring = np.argwhere(dist == dist.max())
            self.goals[agent] = _cell(ring[rng.integers(len(ring))])

    def at_goal(self, agent: str) -> bool:
        return _cell(self.world.agent_pos[0, self._index[agent]]) == self.goals[agent]

    def act(self, observations: Observations, infos: Infos) -> Actions:
        return {agent: step_towards(self._free, _cell(self.world.agent_pos[0, self._index[agent]]),
                                    self.goals[agent]) for agent in observations}


def _cell(row: np.ndarray) -> tuple[int, int]:
    return int(row[0]), int(row[1])


def play(policy: Policy, mission: Mission, seed: int, **env_settings: Any) -> dict[str, float]:
    """One continuous-mode episode: the share of steps connected and whether the agent
    reached its goal (``mission`` tracks the goal; it may also be the one flying)."""
    env = parallel_env(split="test", continuous=True, **env_settings)
    observations, infos = env.reset(seed=seed)
    policy.reset(env)
    mission.reset(env)  # again if it is the policy's task: the same goals
    reached = False
    while env.agents:
        actions = checked_actions(policy, observations, infos)
        observations, _, _, _, infos = env.step(actions)
        reached = reached or mission.at_goal("uav_0")
    world = env.world
    assert world is not None
    return {"connected": 100.0 * int(world.steps_above[0]) / world.config.max_steps,  # as compare's
            "goal": 100.0 * reached, "crash": 100.0 * (not world.alive[0, 0])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="the first test episode")
    parser.add_argument("--distance", type=int, default=10, help="king moves to the goal")
    parser.add_argument("--threshold", type=float, default=0.8,
                        help="FNC that counts as connected (EnvConfig.threshold)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.distance < 1 or args.seed < 0:
        parser.error(f"--episodes and --distance must be >= 1 and --seed >= 0, got "
                     f"{args.episodes}, {args.distance} and {args.seed}")
    try:  # the env's own check, before any episode
        config = EnvConfig.from_kwargs(split="test", continuous=True, threshold=args.threshold)
    except ValueError as err:
        parser.error(str(err))
    farthest = min(config.grid_size - 1, config.max_steps)  # on the map, within an episode
    if args.distance > farthest:
        parser.error(f"--distance must be at most {farthest} king moves (a "
                     f"{config.grid_size}x{config.grid_size} grid, {config.max_steps} steps "
                     f"an episode), got {args.distance}")
    rows = {}
    for label in ("mission", "dvin-tf", "dvin-tf + mission"):
        mission = Mission(args.distance)
        policy: Policy = {"mission": mission, "dvin-tf": ForecastDVINPolicy(),
                          "dvin-tf + mission": ForecastDVINPolicy(task=mission)}[label]
        results = [play(policy, mission, seed, threshold=args.threshold)
                   for seed in range(args.seed, args.seed + args.episodes)]
        rows[label] = {k: float(np.mean([r[k] for r in results])) for k in results[0]}
    print(f"{'planner':<20} {'steps connected %':>17} {'goal reached %':>14} {'crashes %':>9}")
    for label, row in rows.items():
        print(f"{label:<20} {row['connected']:>17.1f} {row['goal']:>14.1f} "
              f"{row['crash']:>9.1f}")
    print(f"{args.episodes} continuous-mode test episodes from seed {args.seed}, threshold "
          f"{args.threshold:g}, goal {args.distance} king moves from the start")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
