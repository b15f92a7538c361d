"""Replayed node motion: the trajectory interface and its sources."""

from __future__ import annotations

from pathlib import Path

from uanet_swarm.mobility.base import PATTERNS, Mobility, MobilityEpisode, Split, check_episode
from uanet_swarm.mobility.synthetic import SyntheticMobility

__all__ = [
    "PATTERNS",
    "Mobility",
    "MobilityEpisode",
    "Split",
    "SyntheticMobility",
    "check_episode",
    "resolve_mobility",
]


def resolve_mobility(spec: str | Path | Mobility) -> Mobility:
    """Turn the env's ``mobility`` setting into a source.

    ``"synthetic"``: the seeded generator of the paper's four patterns; a ``Mobility``
    object is used as it is.
    """
    if isinstance(spec, Mobility):
        return spec
    if spec == "synthetic":
        return SyntheticMobility()
    raise ValueError(f"unknown mobility {spec!r}: expected 'synthetic' or a Mobility object")
