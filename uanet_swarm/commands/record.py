"""``uanet-swarm record``: run a policy for one episode and write it as MP4 or GIF."""

from __future__ import annotations

import argparse
from pathlib import Path

from uanet_swarm.commands._common import add_env_option, parse_env_overrides
from uanet_swarm.config import SPLITS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "record", help="run a policy for one episode and write a video (.mp4 or .gif)",
        description="Play one episode with any planner (a registry name, a weights file or "
                    "your own module:Class), draw every step as docs/rendering.md describes "
                    "and write the frames as an MP4 or a GIF; prints the outcome, steps, "
                    "FNC and decision time.")
    parser.add_argument("--policy", default="random",
                        help="registry name (random, fnc-bfs, dvin, dvin-te, ...), NAME@WEIGHTS, "
                             "module:Class, with options in brackets: 'nsga2-rh[horizon=10]' "
                             "(default: random)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default: 0)")
    parser.add_argument("--split", choices=SPLITS, default=None,
                        help="episode split (default: test, or --env split=...)")
    parser.add_argument("--out", type=Path, default=Path("episode.mp4"),
                        help="output file, .mp4 or .gif (default: episode.mp4)")
    parser.add_argument("--fps", type=int, default=4, help="frames per second (default: 4)")
    parser.add_argument("--hold", type=int, default=0,
                        help="keep the last frame on screen N more frame times (default: 0)")
    parser.add_argument("--no-field", action="store_true",
                        help="leave out the FNC-field heat overlay")
    add_env_option(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from uanet_swarm.video import record_episode

    check_video_flags(args)
    env_settings = parse_env_overrides(args.env)
    env_settings["split"] = args.split or env_settings.get("split", "test")
    summary = record_episode(env_settings, args.policy, args.out, seed=args.seed,
                             fps=args.fps, hold_last=args.hold, show_field=not args.no_field)
    print_summary(summary)
    return 0


def print_summary(summary: dict) -> None:
    """The episode in a few lines: policy, outcome, steps, FNC, decision time, file."""
    fnc = " ".join(f"{value:.3f}" for value in summary["fnc_per_step"])
    print(f"policy:        {summary['policy']}")
    print(f"episode:       seed {summary['seed']} ({summary['split']} split)")
    print(f"outcome:       {summary['outcome']} after {summary['steps']} steps")
    print(f"FNC:           {summary['initial_fnc']:.3f} -> {summary['fnc']:.3f}")
    print(f"FNC per step:  {fnc}")
    print(f"at threshold:  {summary['steps_above']} of {summary['steps']} steps")
    print(f"decision time: {summary['decision_time_s'] * 1e3:.1f} ms in all, "
          f"{summary['decision_time_per_step_s'] * 1e3:.2f} ms per step")
    print(f"video:         {summary['path']} ({summary['frames']} frames)")


def check_video_flags(args: argparse.Namespace) -> None:
    """``--fps`` >= 1 and ``--hold`` >= 0, named as the user typed them."""
    if args.fps < 1:
        raise ValueError(f"--fps must be >= 1, got {args.fps}")
    if getattr(args, "hold", 0) < 0:
        raise ValueError(f"--hold must be >= 0, got {args.hold}")
