"""``uanet-swarm data build`` and ``uanet-swarm data stats``: the shipped ADS-B replay."""

from __future__ import annotations

import argparse
import errno
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from uanet_swarm.config import MAX_SIZES

if TYPE_CHECKING:
    from uanet_swarm.mobility.base import Split
    from uanet_swarm.mobility.replay import ReplayMobility

#: The shipped replay's source, beside the repository (``../shared/data/adsb/`` of a clone),
#: wherever the command runs; absent on a clean clone.
RAW_PARIS = (Path(__file__).resolve().parents[3] / "shared" / "data" / "adsb"
             / "paris_2021-10-07.json.gz")
#: Episodes drawn to count handovers (fewer when they are long: about ``HANDOVER_WORK``
#: node-steps per split at most, a few seconds).
HANDOVER_EPISODES = 200
HANDOVER_WORK = 2_000_000


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="build or describe the replayed flight tracks")
    sub = data.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    build = sub.add_parser("build", help="process ADS-B reports into a replay dataset (.npz)")
    build.add_argument("--from", dest="source", type=Path, required=True,
                       help="ADS-B reports: JSON list (.json/.json.gz), CSV or Parquet")
    build.add_argument("--out", type=Path, required=True,
                       help="output .npz, not an existing file unless --force; to replace "
                            "the shipped replay (which every number in the docs was "
                            "measured on), give its path, uanet_swarm/data/paris_tracks.npz, "
                            "with --force")
    build.add_argument("--force", action="store_true",
                       help="let --out replace an existing file")
    build.add_argument("--stale-s", type=float, default=None, metavar="S",
                       help="treat an aircraft that holds one position for S seconds or "
                            "more as on the ground (stale reports after touchdown; 20 drops "
                            "them from the Paris data; default: keep them, as the shipped "
                            "replay does)")
    build.set_defaults(func=_build)
    stats = sub.add_parser("stats", help="tracks per pattern, episodes per split, import cost")
    stats.add_argument("--tracks", type=Path, default=None,
                       help="a built .npz (default: the shipped Paris replay)")
    stats.add_argument("--raw", type=Path, default=None,
                       help="ADS-B file to time the import of (default: the shipped "
                            "replay's source, ../shared/data/adsb/paris_2021-10-07.json.gz "
                            "beside the clone" + (f", here {RAW_PARIS})" if RAW_PARIS.exists()
                                                  else ", not on this machine: no timing)"))
    stats.add_argument("--n-nodes", type=int, default=49,
                       help=f"replayed nodes per episode, 1..{MAX_SIZES['n_nodes']}")
    stats.add_argument("--n-steps", type=int, default=20,
                       help=f"steps per episode, 1..{MAX_SIZES['max_steps']}")
    stats.add_argument("--solvable", type=int, default=0, metavar="N",
                       help="also measure, over N env episodes per split with the env's "
                            "standard settings (EnvConfig(), not --n-nodes/--n-steps), the "
                            "share in which a cell the agent can reach in time gives "
                            "FNC >= threshold")
    stats.set_defaults(func=_stats)


def _build(args: argparse.Namespace) -> int:
    from uanet_swarm.mobility.adsb import load_reports
    from uanet_swarm.mobility.replay import ReplayConfig, build_tracks, is_zip
    from uanet_swarm.paths import atomic_write, writable_path

    if args.out.suffix != ".npz":
        raise ValueError(f"--out {str(args.out)!r} must end in .npz")
    _check_input(args.source, "--from")
    if args.source.suffix.lower() == ".npz" or is_zip(args.source):
        raise ValueError(f"--from {str(args.source)!r} is a replay dataset (.npz), not ADS-B "
                         f"reports: play it with --env mobility={args.source}")
    config = ReplayConfig(stale_s=args.stale_s) if args.stale_s is not None else None
    out = writable_path(args.out)  # before the seconds of parsing
    if out.exists() and not args.force:  # as train --export and train-forecast --out
        raise FileExistsError(f"--out {str(args.out)!r} exists: choose another path, or "
                              "--force to replace it")
    reports = load_reports(args.source)
    try:
        tracks = build_tracks(reports, config)
    except ValueError as err:  # e.g. no reports, or a span of decades: say which file
        raise ValueError(f"{args.source}: {err}") from None
    with atomic_write(out) as tmp:  # never left half written (the shipped file, perhaps)
        tracks.save(tmp)
    print(f"{len(reports)} reports of {len(reports.icao24_names)} aircraft "
          f"({reports.dropped} dropped) -> {tracks.flight_patterns().size} tracks, cut at "
          f"the split's blocks into {tracks.length.size} pieces of {tracks.uv.shape[0]} "
          f"points: {out} ({out.stat().st_size / 1e3:.0f} kB)")
    cfg = tracks.config
    for name in _empty_splits(tracks):
        print(f"warning: no track falls in the {name} split, so the env cannot draw "
              f"{name} episodes from {out} (every {cfg.test_every}th block of "
              f"{cfg.block_s:g} s is the test split's, the others the training split's): "
              "reports over a longer time give both", file=sys.stderr)
    return 0


def _empty_splits(tracks: Any) -> list[str]:
    """The splits of a ``ReplayTracks`` that hold no track piece."""
    from uanet_swarm.mobility.base import SPLITS

    return [name for s, name in enumerate(SPLITS) if not (tracks.split == s).any()]


def _stats(args: argparse.Namespace) -> int:
    import numpy as np

    from uanet_swarm.config import EnvConfig
    from uanet_swarm.mobility.base import PATTERNS
    from uanet_swarm.mobility.base import SPLITS as splits
    from uanet_swarm.mobility.replay import SHIPPED, ReplayMobility, ReplayTracks

    for flag, value, least, most in (
            ("--n-nodes", args.n_nodes, 1, MAX_SIZES["n_nodes"]),
            ("--n-steps", args.n_steps, 1, MAX_SIZES["max_steps"]),
            ("--solvable", args.solvable, 0, None)):
        if value < least:
            raise ValueError(f"{flag} must be >= {least}, got {value}")
        if most is not None and value > most:
            raise ValueError(f"{flag} must be <= {most}, got {value}")
    # the shipped replay's source is timed only with the shipped replay (or --raw)
    raw = args.raw or (RAW_PARIS if args.tracks is None else None)
    if args.raw is not None:
        _check_input(args.raw, "--raw")
    tracks = ReplayTracks.load(args.tracks or SHIPPED)
    # timed first, printed last: a bad file fails before any line is printed
    cost = _import_cost(raw) if raw is not None and raw.exists() else None
    mob = ReplayMobility(tracks)
    cfg = tracks.config
    print(f"region: {cfg.side_km:g} km square around ({cfg.centre_lat}, {cfg.centre_lon}), "
          f"step {cfg.step_s:g} s, blocks of {cfg.block_s:g} s, every {cfg.test_every}th test")
    flights = tracks.flight_patterns()
    print("tracks per pattern: " + ", ".join(
        f"{name} {int((flights == i).sum())}" for i, name in enumerate(PATTERNS))
        + f" (total {flights.size})")
    grid = EnvConfig().grid_size  # episodes on the env's default grid
    n_episodes = max(1, min(HANDOVER_EPISODES, HANDOVER_WORK // (args.n_nodes * args.n_steps)))
    drawn = (f"{n_episodes} episodes (seeds 0..{n_episodes - 1}, random start frames)"
             if n_episodes > 1 else "1 episode (seed 0, a random start frame)")
    empty = _empty_splits(tracks)
    for s, name in enumerate(splits):
        frames = int(tracks.frames[s])
        if name in empty:
            print(f"{name}: {frames} frames ({frames * cfg.step_s / 60:.0f} min), no track "
                  f"pieces: the env cannot draw {name} episodes from this file")
            continue
        windows = mob.windows(name, args.n_steps)
        wrap = "" if windows else (f" (an episode spans {args.n_steps + 1} frames, more than "
                                   "the time line's: it wraps around to the start)")
        print(f"{name}: {frames} frames ({frames * cfg.step_s / 60:.0f} min), "
              f"{int((tracks.split == s).sum())} track pieces, {windows} disjoint episodes "
              f"of {args.n_steps} steps{wrap}")
        real = np.minimum(tracks.flying(name), args.n_nodes)
        print(f"{name}: {args.n_nodes} replayed nodes per episode: at the start frame, "
              f"{real.mean():.1f} on average (min {real.min()}, max {real.max()}) are "
              "aircraft in the region at that moment, replayed at their real time; the "
              "others are tracks of the same split, time-shifted to fill the slots")
        pieces = tracks.length[tracks.split == s]
        handovers = [mob.episode(np.random.default_rng(seed), args.n_nodes, args.n_steps,
                                 grid, name).handover[1:].sum() for seed in range(n_episodes)]
        print(f"{name}: track pieces {pieces.mean():.1f} steps long on average (median "
              f"{np.median(pieces):.0f}); handovers per episode (a slot's flight ends, "
              f"another takes the slot): mean {np.mean(handovers):.1f} over {drawn}")
    for name in splits if args.solvable > 0 else ():
        if name in empty:
            continue
        share = _solvable_share(mob, name, args.solvable)
        print(f"{name}: solvable by a single relay at the env defaults: {100 * share:.1f} % "
              f"of {args.solvable} episodes")
    if cost is not None and raw is not None:
        print(f"import {raw.name}: {cost[0]:.2f} s, peak {cost[1] / 2**20:.0f} MiB "
              "(Python allocations, tracemalloc)")
    elif raw is not None:
        print(f"import not timed: the shipped replay's source is not at {raw} (give an ADS-B "
              "file with --raw; where to get it: uanet_swarm/data/CREDITS.md)")
    return 0


def _check_input(path: Path, flag: str) -> None:
    """``path`` is an existing file (else an ``OSError`` naming it; a folder also ``flag``)."""
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(path))
    if not path.is_file():
        raise IsADirectoryError(f"{flag} {str(path)!r} is not a file")


def _solvable_share(mob: ReplayMobility, split: Split, n: int) -> float:
    """Share of env episodes where some cell reachable by step t has FNC >= threshold.

    Time-aware: at step t the agent can be on any obstacle-free cell within t king moves
    of its start (a path around obstacles); the swarm is where it is at step t.
    """
    import numpy as np
    from scipy.ndimage import binary_dilation

    from uanet_swarm.config import EnvConfig
    from uanet_swarm.connectivity import fnc_field
    from uanet_swarm.core import reaches_threshold
    from uanet_swarm.scenario import generate_episode

    cfg = EnvConfig(mobility=mob, split=split)
    hits = 0
    for seed in range(n):
        ep = generate_episode(cfg, seed, mob)
        field = fnc_field(ep.mobility.positions[1:], cfg.link_model, cfg.grid_size)
        reach = np.zeros((cfg.grid_size, cfg.grid_size), bool)
        reach[tuple(ep.agent_start[0])] = True
        for t in range(cfg.max_steps):
            reach = binary_dilation(reach, np.ones((3, 3), bool)) & ~ep.obstacles
            if reaches_threshold(field[t][reach], cfg.threshold).any():
                hits += 1
                break
    return hits / n


def _import_cost(path: Path) -> tuple[float, int]:
    import time
    import tracemalloc

    from uanet_swarm.mobility.adsb import load_reports

    t0 = time.perf_counter()
    load_reports(path)
    seconds = time.perf_counter() - t0
    tracemalloc.start()
    try:
        load_reports(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return seconds, peak
