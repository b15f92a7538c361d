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

from uanet_swarm.mobility.base import MobilityEpisode, Split

Segment = tuple[tuple[int, int], tuple[int, int], int]  # (from, to, points); from == to: hold


def _line(a: tuple[int, int], b: tuple[int, int]) -> Segment:
    """The king's path from a (excluded) to b: one cell per axis per step at most."""
    return (a, b, max(abs(b[0] - a[0]), abs(b[1] - a[1])))


def _points(segments: list[Segment], start: int, count: int) -> np.ndarray:
    """Cells ``start .. start + count - 1`` of a flight, generated only where needed."""
    out, offset = [], 0
    for a, b, n in segments:
        if offset + n > start and n > 0:
            k = np.arange(max(start - offset, 0), min(n, start + count - offset)) + 1
            if a == b:
                out.append(np.broadcast_to(np.array(a), (len(k), 2)))
            else:
                frac = k[:, None] / n
                out.append(np.rint(np.array(a) + frac * (np.array(b) - np.array(a))))
        offset += n
        if offset >= start + count:
            break
    return np.concatenate(out).astype(np.int16)


class _Draws:
    """Uniform draws taken from the generator in blocks (one numpy call, not hundreds)."""

    def __init__(self, rng: np.random.Generator, block: int = 4096):
        self.rng, self.block = rng, block
        self.buf, self.i = rng.random(block), 0

    def uniform(self) -> float:
        if self.i == self.block:
            self.buf, self.i = self.rng.random(self.block), 0
        self.i += 1
        return float(self.buf[self.i - 1])

    def integer(self, lo: int, hi: int) -> int:
        """Integer in [lo, hi)."""
        return lo + min(int(self.uniform() * (hi - lo)), hi - lo - 1)

    def edge_point(self, g: int, side: int | None = None) -> tuple[int, int]:
        side = self.integer(0, 4) if side is None else side
        u = self.integer(0, g)
        return ((0, u), (u, g - 1), (g - 1, u), (u, 0))[side]


_LOOP = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0))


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

    def _flight(self, d: _Draws, pattern: int, g: int,
                airports: list[tuple[int, int]]) -> list[Segment]:
        """One flight as segments; its first cell is where the first segment ends."""
        airport = airports[d.integer(0, len(airports))]
        if pattern == 0:  # straight through, south to north
            a = d.edge_point(g, side=2)
            col = min(max(a[1] + d.integer(-(g // 4), g // 4 + 1), 0), g - 1)
            return [(a, a, 1), _line(a, (0, col))]
        if pattern == 1:  # fly in, hold near the airport, fly out
            s = g // 6
            # the circuit (radius up to 3, less on grids under 7 cells) stays in the map
            edge = min(3, (g - 1) // 2)
            hold = tuple(min(max(x + d.integer(-s, s + 1), edge), g - 1 - edge)
                         for x in airport)
            radius = min(d.integer(2, 4), edge)
            corners = [(hold[0] + radius * dr, hold[1] + radius * dc) for dr, dc in _LOOP]
            entry = d.edge_point(g)
            loop = [_line(corners[i], corners[i + 1]) for i in range(8)]
            return ([(entry, entry, 1), _line(entry, corners[0])] + loop * d.integer(1, 4)
                    + [_line(corners[0], d.edge_point(g))])
        if pattern == 2:  # fly in and land, then stay parked
            entry = d.edge_point(g)
            return [(entry, entry, 1), _line(entry, airport),
                    (airport, airport, d.integer(g, 3 * g))]
        # take off after waiting at the airport, fly out
        return [(airport, airport, d.integer(1, g)), _line(airport, d.edge_point(g))]

    def episode(self, rng: np.random.Generator, n_nodes: int, n_steps: int, grid_size: int,
                split: Split) -> MobilityEpisode:
        g = grid_size
        lo, hi = g // 4, max(g - g // 4, g // 4 + 1)
        d = _Draws(rng)
        airports = [(d.integer(lo, hi), d.integer(lo, hi)) for _ in range(self.n_airports)]
        cumulative = np.cumsum(self.pattern_weights) / np.sum(self.pattern_weights)
        length = n_steps + 1
        positions = np.empty((length, n_nodes, 2), np.int16)
        handover = np.zeros((length, n_nodes), bool)
        patterns = np.empty(n_nodes, np.int8)
        for i in range(n_nodes):
            t = 0
            while t < length:
                pattern = min(int(np.searchsorted(cumulative, d.uniform(), side="right")), 3)
                flight = self._flight(d, pattern, g, airports)
                start = 0
                if t == 0:
                    patterns[i] = pattern
                    start = d.integer(0, sum(n for _, _, n in flight))  # start mid-flight
                else:
                    handover[t, i] = True
                # Slower aircraft: each step may pause (only the part replayed is drawn).
                window = _points(flight, start, length - t)
                held = np.repeat(window, 1 + (rng.random(len(window)) < self.p_hold), axis=0)
                take = min(len(held), length - t)
                positions[t:t + take, i] = held[:take]
                t += take
        return MobilityEpisode(positions, patterns, np.array(airports, np.int16), handover)
