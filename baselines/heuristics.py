"""Heuristic planners that see only the present: stay, random, greedy and FNC-BFS.

None of them knows where the replayed nodes will be; each step they read the current
positions (what the observation shows) through ``env.world``. ``fnc-bfs`` is the bar a
learned planner must clear to be worth its training.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from policies.base import Actions, Infos, Observations, Policy, WorldPolicy
from uanet_swarm.core import (
    ACTION_DELTAS,
    FNC_EPS,
    N_ACTIONS,
    STAY,
    as_int,
    compile_kernel,
    king_dilate,
    reaches_threshold,
)
from uanet_swarm.env import UanetParallelEnv

numba: Any
try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps a numpy path
    numba = None

__all__ = ["FncBfsPolicy", "GreedyPolicy", "RandomPolicy", "StayPolicy", "grid_distances"]


class StayPolicy(Policy):
    """Never moves: the floor every planner must clear (the swarm's own motion may connect
    it)."""

    name = "stay"

    def act(self, observations: Observations, infos: Infos) -> Actions:
        return {agent: STAY for agent in observations}


class RandomPolicy(Policy):
    """Uniform over the moves the action mask allows (it never crashes).

    Seeded per episode from ``(seed, episode seed)``, so a comparison gives the same
    moves whatever order the episodes run in.
    """

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = as_int("RandomPolicy seed", seed, minimum=0)
        self._rng = np.random.default_rng(self.seed)

    def reset(self, env: UanetParallelEnv) -> None:
        if env.episode is None:
            raise RuntimeError("policy 'random': call reset(env) after env.reset() first")
        self._rng = np.random.default_rng([self.seed, int(env.episode.seed)])

    def act(self, observations: Observations, infos: Infos) -> Actions:
        return {a: int(self._rng.choice(np.flatnonzero(obs["action_mask"])))
                for a, obs in observations.items()}


class GreedyPolicy(WorldPolicy):
    """One-step look-ahead: the allowed move whose cell has the highest FNC right now.

    FNC of each neighbouring cell comes from the relay field of the current positions (the
    other nodes where they are now). Ties go to staying, then to the lowest action number.
    """

    name = "greedy"

    def act(self, observations: Observations, infos: Infos) -> Actions:
        world = self.world
        g = world.config.grid_size
        out = {}
        for agent, obs in observations.items():
            i = self._index[agent]
            field = world.relay_field(i)[0]
            target = world.agent_pos[0, i] + ACTION_DELTAS
            inside = np.all((target >= 0) & (target < g), axis=1)
            value = np.full(N_ACTIONS, -np.inf)
            ok = inside & (obs["action_mask"] > 0)
            value[ok] = field[target[ok, 0], target[ok, 1]]
            best = np.flatnonzero(value >= value.max() - FNC_EPS)
            out[agent] = STAY if STAY in best else int(best[0])
        return out


def grid_distances(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """King-move BFS distances from ``start`` over ``free`` cells (-1: unreachable).

    A compiled queue BFS (about 17x faster than the numpy frontier loop below, which
    stays as the path without numba; the same distances)."""
    dist = np.full(free.shape, -1, np.int64)
    if numba is not None:
        _queue_bfs(np.ascontiguousarray(free, bool), int(start[0]), int(start[1]), dist)
        return dist
    frontier = np.zeros(free.shape, bool)
    frontier[start] = True
    dist[start] = 0
    d = 0
    while frontier.any():
        d += 1
        frontier = king_dilate(frontier) & free & (dist < 0)
        dist[frontier] = d
    return dist


class FncBfsPolicy(WorldPolicy):
    """Each step: the relay field of the current positions, then a shortest path.

    Target: the nearest reachable cell (king moves, no obstacles) with FNC >= threshold,
    highest FNC first among equally near ones; where there is none, the cell of highest
    FNC, nearest first. The agent takes the first move of a shortest path to it. No
    knowledge of the future: the field is recomputed from where the nodes are now.
    """

    name = "fnc-bfs"

    def prepare(self, env: UanetParallelEnv) -> None:
        super().prepare(env)
        grid_distances(np.ones((2, 2), bool), (0, 0))  # compiles the BFS

    def act(self, observations: Observations, infos: Infos) -> Actions:
        world = self.world
        cfg = world.config
        free = ~world.obstacles[0]
        out = {}
        for agent in observations:
            i = self._index[agent]
            r, c = world.agent_pos[0, i]
            pos = (int(r), int(c))
            field = world.relay_field(i)[0]
            dist = grid_distances(free, pos)
            reachable = dist >= 0
            good = reachable & reaches_threshold(field, cfg.threshold)
            if good.any():
                d = np.where(good, dist, np.iinfo(np.int64).max)
                near = good & (d == d.min())
                score = np.where(near, field, -np.inf)
            else:
                best = np.where(reachable, field, -np.inf)
                top = reachable & (best >= best.max() - FNC_EPS)
                d = np.where(top, dist, np.iinfo(np.int64).max)
                score = np.where(top & (d == d.min()), 1.0, -np.inf)
            target = divmod(int(np.argmax(score)), field.shape[1])
            out[agent] = step_towards(free, pos, target)
        return out


def _queue_bfs(free: np.ndarray, r0: int, c0: int,  # pragma: no cover - compiled
               dist: np.ndarray) -> None:
    """``grid_distances`` into ``dist`` (all -1): each cell enters the queue once."""
    rows, cols = free.shape
    queue = np.empty(rows * cols, np.int64)
    dist[r0, c0] = 0
    queue[0] = r0 * cols + c0
    head, tail = 0, 1
    while head < tail:
        r, c = divmod(queue[head], cols)
        head += 1
        d = dist[r, c] + 1
        for rr in range(max(r - 1, 0), min(r + 2, rows)):
            for cc in range(max(c - 1, 0), min(c + 2, cols)):
                if free[rr, cc] and dist[rr, cc] < 0:
                    dist[rr, cc] = d
                    queue[tail] = rr * cols + cc
                    tail += 1


if numba is not None:
    _queue_bfs = compile_kernel(_queue_bfs)


def step_towards(free: np.ndarray, pos: tuple[int, int], target: tuple[int, int]) -> int:
    """First action of a shortest king-move path over ``free`` cells from ``pos`` to a
    reachable ``target`` (the lowest such action; stay once there)."""
    if pos == target:
        return STAY
    back = grid_distances(free, target)
    g = free.shape[0]
    for a in range(1, N_ACTIONS):
        r, c = pos[0] + int(ACTION_DELTAS[a, 0]), pos[1] + int(ACTION_DELTAS[a, 1])
        if 0 <= r < g and 0 <= c < g and back[r, c] == back[pos] - 1:
            return a
    return STAY  # pragma: no cover - target is reachable, so a step towards it exists
