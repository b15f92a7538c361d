"""The trajectory interface every mobility source implements.

A mobility source turns a random generator into one episode of replayed motion: an integer
array ``(n_steps + 1, n_nodes, 2)`` of grid cells ``(row, col)``, row 0 at the north edge.
Row ``t`` is where every replayed node is after ``t`` env steps. Every cell lies inside the
``grid_size`` x ``grid_size`` map and no node moves more than ``max_speed`` cells
(Chebyshev distance) between consecutive rows, except where a node slot is handed over to
a new flight (``MobilityEpisode.handover``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from uanet_swarm.core import is_int

Split = Literal["train", "test"]
#: The episode splits, in the order of their seed streams and replay indices.
SPLITS: tuple[Split, ...] = ("train", "test")

#: The paper's four mobility patterns (Fig. 4), as integer labels.
PATTERNS: tuple[str, ...] = ("straight", "fly_in", "land", "take_off")


@dataclass(frozen=True)
class MobilityEpisode:
    """Replayed motion of one episode.

    Attributes:
        positions: int16 ``(n_steps + 1, n_nodes, 2)`` cells ``(row, col)``.
        patterns: int8 ``(n_nodes,)`` index into ``PATTERNS`` of each slot's flight at t = 0.
        airports: int16 ``(n_airports, 2)`` airport cells (for drawing; may be empty).
        handover: bool ``(n_steps + 1, n_nodes)``, True where a slot starts a new flight at
            that step (a jump, not a move); all False at t = 0.
    """

    positions: np.ndarray
    patterns: np.ndarray
    airports: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int16))
    #: None at construction means no handovers; ``__post_init__`` makes it the array
    handover: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        pos = self.positions
        if not isinstance(pos, np.ndarray) or not isinstance(self.patterns, np.ndarray):
            raise ValueError(f"positions and patterns must be numpy arrays, got "
                             f"{type(pos).__name__} and {type(self.patterns).__name__}")
        if pos.ndim != 3 or pos.shape[2] != 2:
            raise ValueError(f"positions must be (n_steps+1, n_nodes, 2), got {pos.shape}")
        if self.patterns.shape != (pos.shape[1],):
            raise ValueError(
                f"patterns must be ({pos.shape[1]},), got {self.patterns.shape}"
            )
        if self.handover is None:
            object.__setattr__(self, "handover", np.zeros(pos.shape[:2], bool))


@runtime_checkable
class Mobility(Protocol):
    """A source of replayed node motion (synthetic generator, ADS-B replay, ...)."""

    @property
    def max_speed(self) -> int:
        """Most cells (Chebyshev) a node moves per step (read-only: a property or a plain
        attribute of the implementation)."""
        ...

    def episode(
        self,
        rng: np.random.Generator,
        n_nodes: int,
        n_steps: int,
        grid_size: int,
        split: Split,
    ) -> MobilityEpisode:
        """Draw one episode of ``n_nodes`` replayed nodes for ``n_steps`` steps.

        ``split="test"`` episodes must never show a configuration used by ``"train"``.
        The result is a pure function of the generator's state and the arguments.
        """
        ...


def speed_of(source: object) -> int:
    """``source.max_speed`` as an int: a ``ValueError`` naming the value unless it is a
    whole number of cells >= 0 (an int, not 1.5, "1" or True)."""
    speed: Any = getattr(source, "max_speed", None)
    if not is_int(speed) or speed < 0:
        raise ValueError(f"mobility max_speed must be an int >= 0 (cells per step), got "
                         f"{speed!r} from {type(source).__name__}")
    return int(speed)


def check_episode(ep: MobilityEpisode, n_nodes: int, n_steps: int, grid_size: int,
                  max_speed: int) -> None:
    """Raise ``ValueError`` unless ``ep`` honours the trajectory interface (shapes, dtypes,
    cells in the map, speed); the message names the field."""
    if not isinstance(ep, MobilityEpisode):
        raise ValueError(f"episode mobility must be a MobilityEpisode, got {type(ep).__name__}")
    pos = ep.positions
    check_array("positions", pos, "iu", (n_steps + 1, n_nodes, 2))
    # labels only (colours, statistics): any whole numbers that index PATTERNS
    check_array("patterns", ep.patterns, "iuf", (n_nodes,))
    labels = ep.patterns
    if labels.size and (not np.array_equal(labels, np.round(labels)) or labels.min() < 0
                        or labels.max() >= len(PATTERNS)):
        raise ValueError(f"episode patterns must index PATTERNS (0..{len(PATTERNS) - 1}), got "
                         f"{np.unique(labels).tolist()}")
    check_array("handover", ep.handover, "b", (n_steps + 1, n_nodes))
    airports = ep.airports
    if isinstance(airports, np.ndarray) and airports.size == 0:
        airports = np.zeros((0, 2), np.int16)  # none, whatever the empty array's shape
    check_array("airports", airports, "iu", None)
    if airports.ndim != 2 or airports.shape[1] != 2:
        raise ValueError(f"episode airports must be (n_airports, 2), got {airports.shape}")
    if pos.size and (pos.min() < 0 or pos.max() >= grid_size):
        raise ValueError(f"episode leaves the {grid_size}x{grid_size} map")
    if airports.size and (airports.min() < 0 or airports.max() >= grid_size):
        raise ValueError(f"episode airports {airports.tolist()} leave the "
                         f"{grid_size}x{grid_size} map")
    step = np.abs(np.diff(pos.astype(np.int32), axis=0)).max(axis=2, initial=0)
    jumps = step > max_speed
    if pos.size and np.any(jumps & ~ep.handover[1:]):
        raise ValueError(f"a node moves more than max_speed={max_speed} cells in one step")


def check_array(name: str, value: object, kinds: str, shape: tuple[int, ...] | None) -> None:
    """``value`` must be a numpy array of a dtype kind in ``kinds`` (and ``shape``), else a
    ``ValueError`` naming the episode field ``name``."""
    what = {"iu": "an integer", "iuf": "a numeric", "b": "a bool"}[kinds]
    if not isinstance(value, np.ndarray) or value.dtype.kind not in kinds:
        got = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
        raise ValueError(f"episode {name} must be {what} array, got {got}")
    if shape is not None and value.shape != shape:
        raise ValueError(f"episode {name} {value.shape} != {shape}")
