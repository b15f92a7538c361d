"""Episodes from seeds: replayed motion, obstacles and the agents' start cells.

``generate_episode(config, seed)`` is a pure function: the same seed and config give the
same episode bit for bit. The random stream is
``SeedSequence(seed, spawn_key=(SPLITS.index(split),))``, so the train and test splits
draw from independent streams; a mobility source with recorded data (the ADS-B replay)
also keeps their time windows disjoint.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from uanet_swarm.config import SPLITS, EnvConfig
from uanet_swarm.connectivity import network_connectivity
from uanet_swarm.core import is_finite_real, is_int, reaches_threshold, short_repr
from uanet_swarm.mobility import (
    Mobility,
    MobilityEpisode,
    check_episode,
    resolve_mobility,
    speed_of,
)
from uanet_swarm.mobility.base import check_array


class StartsSolvedWarning(UserWarning):
    """No draw gave a start below the threshold: the episode is solved at t = 0.

    Success is still judged after each step, when the nodes have moved, so a solved
    start is likely, not certain, to succeed on the first step.

    The message names the settings, not the episode, so Python's default filter shows it
    once per setting, not once per episode; ``seed`` and ``fnc`` say which and how."""

    seed: int
    fnc: float

    @classmethod
    def of(cls, seed: int, fnc: float, config: EnvConfig) -> StartsSolvedWarning:
        links = (f"comm_range={config.comm_range}" if config.links is None
                 else f"links={_name_of(config.links)}")  # the setting that decides them
        warning = cls(f"an episode starts solved: no draw in max_reset_tries="
                      f"{config.max_reset_tries} gave FNC at t = 0 below threshold="
                      f"{config.threshold} ({links}, n_nodes={config.n_nodes}, "
                      f"grid_size={config.grid_size}); the warning's seed and fnc name "
                      "the episode")
        warning.seed, warning.fnc = int(seed), float(fnc)  # kept by pickle (__dict__)
        return warning


def _name_of(links: Any) -> str:
    """A link model as a warning names it: its short repr, or its type's name where the
    repr is object's own (an address, other for every instance) or fails."""
    if type(links).__repr__ is object.__repr__:
        return f"<{type(links).__name__}>"
    try:
        return short_repr(links, limit=200)  # a model with a few settings stays whole
    except Exception:  # a user's __repr__ may raise: the warning still comes
        return f"<{type(links).__name__}>"


@dataclass(frozen=True)
class Episode:
    """One scenario: everything the simulator needs to replay an episode.

    Attributes:
        seed: the seed it was generated from.
        mobility: replayed motion of the ``n_nodes - n_agents`` other nodes.
        obstacles: bool ``(G, G)``; never on a cell a replayed node uses.
        agent_start: int16 ``(n_agents, 2)`` start cells of the learning agents.
        initial_fnc: FNC at t = 0 (below the threshold unless no redraw could make it so).
    """

    seed: int
    mobility: MobilityEpisode
    obstacles: np.ndarray
    agent_start: np.ndarray
    initial_fnc: float


def check_seed(seed: Any, what: str = "seed") -> int:
    """``seed`` as a Python int, or ``ValueError`` naming it (non-negative ints only, no
    bools)."""
    if not is_int(seed) or seed < 0:
        raise ValueError(f"{what} must be a non-negative int, got {seed!r}")
    return int(seed)


def episode_rng(seed: int, split: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(check_seed(seed),
                                                        spawn_key=(SPLITS.index(split),)))


def check_episode_fits(episode: Episode, config: EnvConfig, mobility: Mobility) -> None:
    """Raise ``ValueError``, naming the field, unless ``episode`` can be replayed under
    ``config`` (dtypes and shapes included)."""
    g, k = config.grid_size, config.n_agents
    if not isinstance(episode, Episode):
        raise ValueError(f"expected an Episode, got {episode!r}")
    check_seed(episode.seed, "episode seed")
    fnc = episode.initial_fnc
    if not is_finite_real(fnc) or not 0.0 <= float(fnc) <= 1.0:
        raise ValueError(f"episode initial_fnc must be a number in [0, 1], got {fnc!r}")
    check_episode(episode.mobility, config.n_nodes - k, config.max_steps, g,
                  speed_of(mobility))
    obstacles, start = episode.obstacles, episode.agent_start
    check_array("obstacles", obstacles, "b", (g, g))
    check_array("agent_start", start, "iu", None)
    if start.shape != (k, 2) or start.min() < 0 or start.max() >= g:
        raise ValueError(f"episode agent_start {start.tolist()} is not {k} cells in the map")
    if obstacles[start[:, 0], start[:, 1]].any():
        raise ValueError(f"an agent starts on an obstacle: {start.tolist()}")
    if config.agent_collision == "block" and len(np.unique(start, axis=0)) < k:
        raise ValueError(f"episode agent_start {start.tolist()} puts two agents on one cell, "
                         f"which agent_collision='block' forbids")


def generate_episode(config: EnvConfig, seed: int, mobility: Mobility | None = None) -> Episode:
    """Draw the episode of ``seed`` (Section 4: obstacles "set in proper positions")."""
    rng = episode_rng(seed, config.split)
    source = mobility if mobility is not None else resolve_mobility(config.mobility)
    speed = speed_of(source)
    g, k = config.grid_size, config.n_agents
    for _ in range(config.max_reset_tries):
        mob = source.episode(rng, config.n_nodes - k, config.max_steps, g, config.split)
        check_episode(mob, config.n_nodes - k, config.max_steps, g, speed)
        used = np.zeros((g, g), bool)
        cells = mob.positions.reshape(-1, 2)
        used[cells[:, 0], cells[:, 1]] = True
        if len(mob.airports):
            used[mob.airports[:, 0], mob.airports[:, 1]] = True  # runways stay clear
        free = np.flatnonzero(~used)
        n_obst = int(round(config.obstacle_density * free.size))
        obstacles = np.zeros(g * g, bool)
        obstacles[rng.choice(free, n_obst, replace=False)] = True
        open_cells = np.flatnonzero(~obstacles)
        if config.agent_collision == "block" and open_cells.size < k:
            raise ValueError(f"episode {seed}: {open_cells.size} open cells for n_agents={k} "
                             f"agents in separate cells (agent_collision='block'); lower "
                             f"obstacle_density={config.obstacle_density} or n_agents")
        starts = rng.choice(open_cells, k, replace=config.agent_collision == "allow")
        agent_start = np.stack(np.divmod(starts, g), axis=1).astype(np.int16)
        nodes = np.concatenate([agent_start, mob.positions[0]])
        _, fnc = network_connectivity(nodes, config.link_model)
        if not reaches_threshold(fnc, config.threshold):
            break
    else:
        warnings.warn(StartsSolvedWarning.of(seed, float(fnc), config), stacklevel=2)
    return Episode(int(seed), mob, obstacles.reshape(g, g), agent_start, float(fnc))
