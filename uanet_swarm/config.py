"""The environment's one validated configuration object, with the paper's values as defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from uanet_swarm.connectivity import DiskLinks, LinkModel
from uanet_swarm.core import is_int, short_repr
from uanet_swarm.mobility.base import SPLITS, Split, speed_of

COLLISION_RULES = ("allow", "block")
RENDER_MODES = ("human", "rgb_array")
LOOKAHEAD_SOURCES = ("forecast", "replay")
#: Upper bounds of :class:`EnvConfig`'s sizes, far above any scenario of the paper's kind
#: (50 nodes, 32 cells, 20 steps), so that a typo fails here with the value named rather
#: than as a numpy allocation error or a run that never ends.
MAX_SIZES = {"n_nodes": 2000, "grid_size": 1024, "max_steps": 10_000, "history": 64,
             "max_reset_tries": 100_000}
#: Built-in mobility sources (``mobility.resolve_mobility``); anything else is a file.
MOBILITY_NAMES = ("paris", "paris-v2", "synthetic")


def parse_key_values(items: list[str], what: str) -> dict[str, Any]:
    """``["n_nodes=30", "continuous=true"]`` -> ``{"n_nodes": 30, "continuous": True}``.

    Values become an int, then a float, then a bool (``true``/``false``), then None
    (``none``), then a tuple of ints (``lookahead=2,4``, also written ``(2,4)``,
    ``[2,4]``, ``(4,)`` or ``()``), else stay a string. Raises ``ValueError`` naming the
    first bad item, as "bad ``what`` item".
    """
    values: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ValueError(f"bad {what} item {item!r}: expected key=value")
        if key in values:
            raise ValueError(f"bad {what} item {item!r}: {key!r} given twice")
        values[key] = _parse_value(raw.strip())
    return values


def _parse_value(raw: str) -> Any:
    for kind in (int, float):
        try:
            return kind(raw)
        except ValueError:
            pass
    lowered = raw.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    bracketed = len(raw) >= 2 and raw[0] + raw[-1] in ("()", "[]")
    parts = (raw[1:-1] if bracketed else raw).split(",")
    if bracketed and parts[-1].strip() == "":  # "(4,)", "()"
        parts = parts[:-1]
    if (len(parts) > 1 or bracketed) and all(p.strip().lstrip("-").isdigit() for p in parts):
        return tuple(int(p) for p in parts)
    return raw


def reject_unknown_fields(cls: type, values: dict[str, Any], what: str) -> None:
    """Raise ``ValueError`` naming the keys of ``values`` that are not fields of ``cls``
    (or ``values`` itself, unless it is a dict)."""
    if not isinstance(values, dict):
        raise ValueError(f"{what}s must be a dict, got {values!r} ({type(values).__name__})")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {what}(s) {unknown}; known: {sorted(known)}")


@dataclass(frozen=True)
class EnvConfig:
    """Settings of a UANET swarm episode. Every field is validated in ``__post_init__``."""

    n_nodes: int = 50
    """UAV nodes in total, learning agents included (paper: 50)."""
    n_agents: int = 1
    """Learning agents ``uav_0 ...``; the other ``n_nodes - n_agents`` replay trajectories."""
    grid_size: int = 32
    """The map is ``grid_size`` x ``grid_size`` cells."""
    comm_range: float = 6.0
    """Link range in cells for the default disk link model (paper: 6 grids)."""
    threshold: float = 1.0
    """FNC at or above which the episode succeeds (paper: 100 %)."""
    max_steps: int = 20
    """Truncation after this many steps (our choice: the paper gives no limit, only mean
    episode lengths of 17 steps in training and 16 in testing)."""
    obstacle_density: float = 0.05
    """Share of the cells no replayed node uses that become obstacles."""
    mobility: Any = "paris"
    """``"paris"`` (replayed real flight tracks), ``"synthetic"`` (the four patterns), a
    file of tracks or ADS-B reports, or a ``Mobility`` object."""
    split: Split = "train"
    """``"train"`` or ``"test"``: independent random streams; the real replay also keeps
    their time windows disjoint, so a test episode never shows a training configuration."""
    reward_success: float = 1.0
    """Reward to every live agent when FNC >= threshold (paper: +1)."""
    reward_crash: float = -1.0
    """Reward to an agent that moves onto an obstacle or off the map (paper: -1)."""
    reward_step: float = -0.05
    """Reward for every other step (paper: -0.05)."""
    continuous: bool = False
    """Running-phase mode: success does not end the episode; it runs to ``max_steps`` and
    every step at or above threshold earns ``reward_success``."""
    agent_collision: str = "allow"
    """``"allow"``: agents may share a cell (UAVs at different altitudes); ``"block"``:
    moves that would put two agents in one cell are cancelled (those agents stay)."""
    history: int = 0
    """Extra observation channels with the nodes' positions 1..history steps ago."""
    fnc_field_channel: bool = False
    """Add the FNC field (FNC a relay at each cell would give) as an observation channel."""
    lookahead: tuple[int, ...] = ()
    """Steps ahead ``h`` (e.g. ``(2, 4)``): one observation channel each, the FNC field of
    the other nodes' positions ``h`` steps from now, per ``lookahead_source``."""
    lookahead_source: str = "forecast"
    """Where the look-ahead positions come from: ``"forecast"``, a constant-velocity
    forecast from the replayed nodes' observed past (``mobility.forecast``, as
    ``fnc-predict``); or ``"replay"``, the replay's true future: privileged information,
    for diagnostics only (as if the flight plans were known)."""
    links: LinkModel | None = None
    """Link model; ``None`` means disk links of radius ``comm_range``."""
    render_mode: str | None = None
    """``None``, ``"human"`` or ``"rgb_array"``."""
    max_reset_tries: int = 64
    """Scenario redraws allowed to find a start with FNC < threshold."""

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise ValueError(f"invalid {name}={short_repr(getattr(self, name))}: {why}")

        for name in ("n_nodes", "n_agents", "grid_size", "max_steps", "history",
                     "max_reset_tries"):
            value = getattr(self, name)
            if not is_int(value):
                fail(name, "must be an int")
            object.__setattr__(self, name, int(value))  # numpy ints: plain, JSON-able
            if name in MAX_SIZES and value > MAX_SIZES[name]:
                fail(name, f"must be <= {MAX_SIZES[name]}")
        if self.n_nodes < 2:
            fail("n_nodes", "need at least 2 nodes")
        if not 1 <= self.n_agents <= self.n_nodes:
            fail("n_agents", f"must be between 1 and n_nodes={self.n_nodes}")
        if self.grid_size < 4:
            fail("grid_size", "the grid must be at least 4x4")
        if self.max_steps < 1:
            fail("max_steps", "must be >= 1")
        if self.history < 0:
            fail("history", "must be >= 0")
        if self.max_reset_tries < 1:
            fail("max_reset_tries", "must be >= 1")
        if isinstance(self.lookahead, list):
            object.__setattr__(self, "lookahead", tuple(self.lookahead))
        elif is_int(self.lookahead):
            object.__setattr__(self, "lookahead", (self.lookahead,))  # --env lookahead=4
        if not isinstance(self.lookahead, tuple) or not all(
                is_int(h) and 1 <= h <= MAX_SIZES["max_steps"] for h in self.lookahead):
            fail("lookahead", f"must be a tuple of ints in 1..{MAX_SIZES['max_steps']}")
        object.__setattr__(self, "lookahead", tuple(int(h) for h in self.lookahead))
        if len(set(self.lookahead)) != len(self.lookahead):
            fail("lookahead", "has a repeated step")
        if self.lookahead_source not in LOOKAHEAD_SOURCES:
            fail("lookahead_source", f"must be one of {LOOKAHEAD_SOURCES}")
        for name in ("comm_range", "threshold", "obstacle_density", "reward_success",
                     "reward_crash", "reward_step"):
            value = getattr(self, name)
            if isinstance(value, np.integer):  # numpy scalars become Python numbers
                object.__setattr__(self, name, int(value))
            elif isinstance(value, np.floating):
                object.__setattr__(self, name, float(value))
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
                    value):
                fail(name, "must be a finite number" + (
                    ", not a tuple (in --env a comma separates a tuple's items; the "
                    "decimal mark is a point)"
                    if isinstance(value, tuple) else ""))
        if self.comm_range <= 0:
            fail("comm_range", "must be > 0")
        if not 0.0 <= self.threshold <= 1.0:
            fail("threshold", "must be in [0, 1]")
        if not 0.0 <= self.obstacle_density < 1.0:
            fail("obstacle_density", "must be in [0, 1)")
        if self.split not in SPLITS:
            fail("split", f"must be one of {SPLITS}")
        if self.agent_collision not in COLLISION_RULES:
            fail("agent_collision", f"must be one of {COLLISION_RULES}")
        if self.render_mode is not None and self.render_mode not in RENDER_MODES:
            fail("render_mode", f"must be None or one of {RENDER_MODES}")
        for name in ("continuous", "fnc_field_channel"):
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                fail(name, "must be True or False (true or false in --env)")
            object.__setattr__(self, name, bool(value))
        if self.links is not None and not isinstance(self.links, LinkModel):
            fail("links", "must implement uanet_swarm.connectivity.LinkModel")
        if isinstance(self.mobility, Path):  # a path is a file, even Path("paris")
            if not self.mobility.is_file():
                fail("mobility", f"no such file (the built-in sources are the strings "
                                 f"{MOBILITY_NAMES})")
        elif isinstance(self.mobility, str):
            if self.mobility not in MOBILITY_NAMES:
                path = Path(self.mobility)
                if path.is_dir():
                    fail("mobility", "is a directory, not a file of tracks or reports")
                if not path.suffix and not path.is_file():
                    fail("mobility", f"expected one of {MOBILITY_NAMES}, a file path or a "
                                     "Mobility object")
                if not path.is_file():
                    fail("mobility", "no such file")
        elif not callable(getattr(self.mobility, "episode", None)):
            fail("mobility", "must be a name, a path or a Mobility object (one with "
                             "episode(...) and max_speed)")
        else:
            try:
                speed_of(self.mobility)
            except ValueError as err:
                fail("mobility", str(err))
        if self.n_agents > self.grid_size * self.grid_size // 2:
            fail("n_agents", f"too many agents for a {self.grid_size}x{self.grid_size} grid")

    @property
    def link_model(self) -> LinkModel:
        return self.links if self.links is not None else DiskLinks(float(self.comm_range))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> EnvConfig:
        """Build from keywords, naming any unknown key."""
        reject_unknown_fields(cls, kwargs, "env setting")
        return cls(**kwargs)

    def replace(self, **changes: Any) -> EnvConfig:
        current = {f.name: getattr(self, f.name) for f in fields(self)}
        return EnvConfig.from_kwargs(**{**current, **changes})
