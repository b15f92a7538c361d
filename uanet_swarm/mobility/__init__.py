"""Replayed node motion: the trajectory interface and its sources."""

from __future__ import annotations

import functools
import threading
from pathlib import Path

from uanet_swarm.mobility.base import (
    PATTERNS,
    Mobility,
    MobilityEpisode,
    Split,
    check_episode,
    speed_of,
)
from uanet_swarm.mobility.replay import ReplayMobility
from uanet_swarm.mobility.synthetic import SyntheticMobility

__all__ = [
    "PATTERNS",
    "Mobility",
    "MobilityEpisode",
    "ReplayMobility",
    "Split",
    "SyntheticMobility",
    "check_episode",
    "resolve_mobility",
    "speed_of",
]


def resolve_mobility(spec: str | Path | Mobility) -> Mobility:
    """Turn the env's ``mobility`` setting into a source.

    ``"paris"``: the shipped replay of real flight tracks around Paris-CDG;
    ``"paris-v2"``: the same reports without the stale ones after touchdown, and no two
    slots on one track at one point (docs/mobility.md, Known limits);
    ``"synthetic"``: the seeded generator of the paper's four patterns; a path: a replay
    dataset (``.npz`` from ``uanet-swarm data build``) or a file of ADS-B reports (JSON,
    CSV, Parquet) processed with the default settings (a file without a suffix is read
    by its first bytes), read once while the file stays as it is (training resolves the
    setting for every batch: :func:`_file_source`); a ``Mobility`` object is used as it
    is.
    """
    if isinstance(spec, Mobility):
        return spec
    if spec == "paris":
        return _paris()
    if spec == "paris-v2":
        return _paris_v2()
    if spec == "synthetic":
        return SyntheticMobility()
    if isinstance(spec, Path) or (isinstance(spec, str)
                                  and (Path(spec).suffix or Path(spec).is_file())):
        return _file_source(Path(spec))
    raise ValueError(f"unknown mobility {spec!r}: expected 'paris', 'paris-v2', 'synthetic', "
                     "a file path or a Mobility object")


@functools.lru_cache(maxsize=1)
def _paris() -> ReplayMobility:
    return ReplayMobility.paris()


@functools.lru_cache(maxsize=1)
def _paris_v2() -> ReplayMobility:
    return ReplayMobility.paris_v2()


_FILES: dict[tuple[str, int, int, int, int, int], ReplayMobility] = {}  # the last few read
_FILES_LOCK = threading.Lock()


def _file_source(path: Path) -> ReplayMobility:
    """The replay of a file, from :data:`_FILES` while the file is the one it was read
    from: the same path, device and inode, size, modification and change times (a copy
    that keeps the modification time, or ``os.utime``, changes the change time). A file
    of reports takes seconds to process."""
    try:
        stat = path.stat()
        key = (str(path.resolve()), stat.st_dev, stat.st_ino, stat.st_size,
               stat.st_mtime_ns, stat.st_ctime_ns)
    except OSError:  # missing or unreadable: from_file names it
        return ReplayMobility.from_file(path)
    with _FILES_LOCK:  # held while reading too: threads asking at once read it once
        source = _FILES.get(key)
        if source is None:
            source = ReplayMobility.from_file(path)
            if len(_FILES) >= 4:
                del _FILES[next(iter(_FILES))]  # the oldest
            _FILES[key] = source
    return source
