"""A seeded generator of the paper's four mobility patterns (Fig. 4).

(a) ``straight``: enters at the south edge and flies roughly north, out of the map;
(b) ``fly_in``: flies in, holds in a circuit near an airport without landing, flies out;
(c) ``land``: flies in to an airport cell and stays there (landed);
(d) ``take_off``: waits at an airport cell, then flies out to an edge.

Each node slot replays a chain of such flights; when one ends, the slot is handed over
to the next (``MobilityEpisode.handover``), so exactly ``n_nodes`` nodes are in the map at
every step. The first flight starts at a random phase so the swarm at t = 0 is spread out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uanet_swarm.mobility.base import PATTERNS, MobilityEpisode, Split


def _line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cells from a to b, moving at most one cell per axis per step (a king's path)."""
    n = int(np.abs(b - a).max())
    if n == 0:
        return a[None].copy()
    k = np.arange(n + 1)[:, None] / n
    return np.rint(a + k * (b - a)).astype(np.int64)


def _edge_point(rng: np.random.Generator, g: int, side: int | None = None) -> np.ndarray:
    side = int(rng.integers(4)) if side is None else side
    u = int(rng.integers(g))
    return np.array([(0, u), (u, g - 1), (g - 1, u), (u, 0)][side])


@dataclass(frozen=True)
class SyntheticMobility:
    """The four patterns on an empty sky, drawn from a seed.

    Attributes:
        pattern_weights: probabilities of straight, fly_in, land, take_off.
        n_airports: airports drawn per episode in the central half of the map.
        p_hold: chance per step that a flight pauses (slower aircraft), in [0, 1).
    """

    pattern_weights: tuple[float, float, float, float] = (0.4, 0.2, 0.2, 0.2)
    n_airports: int = 2
    p_hold: float = 0.25
    max_speed: int = 1

    def __post_init__(self) -> None:
        w = np.asarray(self.pattern_weights, float)
        if w.shape != (4,) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"pattern_weights must be 4 non-negative weights, got "
                             f"{self.pattern_weights!r}")
        if self.n_airports < 1:
            raise ValueError(f"n_airports must be >= 1, got {self.n_airports!r}")
        if not 0 <= self.p_hold < 1:
            raise ValueError(f"p_hold must be in [0, 1), got {self.p_hold!r}")

    def _flight(self, rng: np.random.Generator, pattern: int, g: int,
                airports: np.ndarray) -> np.ndarray:
        airport = airports[rng.integers(len(airports))]
        if pattern == 0:  # straight through, south to north
            a = _edge_point(rng, g, side=2)
            b = np.array([0, np.clip(a[1] + rng.integers(-g // 4, g // 4 + 1), 0, g - 1)])
            path = _line(a, b)
        elif pattern == 1:  # fly in, hold near the airport, fly out
            hold = np.clip(airport + rng.integers(-g // 6, g // 6 + 1, 2), 3, g - 4)
            radius = int(rng.integers(2, 4))
            corners = hold + radius * np.array([(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0),
                                                (1, -1), (0, -1), (-1, -1), (-1, 0)])
            loop = np.concatenate([_line(corners[i], corners[i + 1])[1:] for i in range(8)])
            laps = int(rng.integers(1, 4))
            path = np.concatenate([_line(_edge_point(rng, g), corners[0]),
                                   np.tile(loop, (laps, 1)),
                                   _line(corners[0], _edge_point(rng, g))[1:]])
        elif pattern == 2:  # fly in and land, then stay parked
            path = np.concatenate([_line(_edge_point(rng, g), airport),
                                   np.repeat(airport[None], int(rng.integers(g, 3 * g)), 0)])
        else:  # take off after waiting at the airport, fly out
            path = np.concatenate([np.repeat(airport[None], int(rng.integers(1, g)), 0),
                                   _line(airport, _edge_point(rng, g))[1:]])
        hold = rng.random(len(path)) < self.p_hold
        return np.repeat(path, np.where(hold, 2, 1), axis=0)

    def episode(self, rng: np.random.Generator, n_nodes: int, n_steps: int, grid_size: int,
                split: Split) -> MobilityEpisode:
        g = grid_size
        lo, hi = g // 4, g - g // 4
        airports = rng.integers(lo, max(hi, lo + 1), (self.n_airports, 2))
        weights = np.asarray(self.pattern_weights, float)
        weights = weights / weights.sum()
        length = n_steps + 1
        positions = np.empty((length, n_nodes, 2), np.int16)
        handover = np.zeros((length, n_nodes), bool)
        patterns = np.empty(n_nodes, np.int8)
        for i in range(n_nodes):
            t = 0
            while t < length:
                pattern = int(rng.choice(len(PATTERNS), p=weights))
                path = self._flight(rng, pattern, g, airports)
                if t == 0:
                    patterns[i] = pattern
                    path = path[rng.integers(len(path)):]  # start mid-flight
                else:
                    handover[t, i] = True
                take = min(len(path), length - t)
                positions[t:t + take, i] = path[:take]
                t += take
        return MobilityEpisode(positions, patterns, airports.astype(np.int16), handover)
