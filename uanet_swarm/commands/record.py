"""``uanet-swarm record``: run a policy for one episode and write it as MP4 or GIF."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from uanet_swarm.commands._common import (
    add_env_option,
    parse_env_overrides,
    solved_starts,
    split_of,
)
from uanet_swarm.config import SPLITS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "record", help="run a policy for one episode and write a video (.mp4 or .gif)",
        description="Play one episode with any planner (a registry name, a weights file or "
                    "your own module:Class), draw every step as docs/rendering.md describes "
                    "and write the frames as an MP4 or a GIF; prints the outcome, steps, "
                    "FNC at the start and after each step, and decision time.")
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
    check_video_flags(args)
    env_settings = parse_env_overrides(args.env)
    env_settings["split"] = split_of(args.split, env_settings)
    return play(env_settings, args.policy, args.out, args.seed, args.fps, args.hold,
                show_field=not args.no_field)


def play(env_settings: dict[str, Any], policy: Any, out: Path, seed: int, fps: int,
         hold_last: int, show_field: bool = True) -> int:
    """Record the episode (:func:`~uanet_swarm.video.record_episode`) and print its
    summary; an episode that starts solved is a line of it, not a Python warning."""
    from uanet_swarm.video import record_episode

    with solved_starts() as solved:
        summary = record_episode(env_settings, policy, out, seed=seed, fps=fps,
                                 hold_last=hold_last, show_field=show_field)
    print_summary(summary, starts_solved=bool(solved))
    return 0


def print_summary(summary: dict, starts_solved: bool = False) -> None:
    """The episode in a few lines: policy, outcome, steps, FNC at the start and after each
    step, decision time (the first step's apart from the median of the rest), file; and,
    if ``starts_solved``, a note that it started solved."""
    start, *after = (f"{value:.3f}" for value in summary["fnc_per_step"])
    by_step = f"start {start}" + (f", then {' '.join(after)}" if after else "")
    print(f"policy:        {summary['policy']}")
    print(f"episode:       seed {summary['seed']} ({summary['split']} split)")
    if starts_solved:
        print(f"note:          the episode starts solved: no draw gave a start below the "
              f"threshold (FNC {summary['initial_fnc']:.3f} at t = 0); success is still "
              "judged after each step, when the nodes have moved")
    print(f"outcome:       {summary['outcome']} after {_steps(summary['steps'])}")
    print(f"FNC:           {summary['initial_fnc']:.3f} -> {summary['fnc']:.3f}")
    print(f"FNC by step:   {by_step}")
    print(f"at threshold:  {summary['steps_above']} of {_steps(summary['steps'])} "
          f"(FNC >= {summary['threshold']:.2f})")
    print(f"decision time: {summary['decision_time_s'] * 1e3:.1f} ms in all, "
          f"{summary['decision_time_per_step_s'] * 1e3:.2f} ms per step")
    if summary["steps"] > 1:
        print(f"first step:    {summary['decision_time_first_s'] * 1e3:.1f} ms, then a "
              f"median of {summary['decision_time_median_s'] * 1e3:.2f} ms per step "
              "(the policy's one-time set-up not counted)")
    print(f"video:         {summary['path']} ({summary['frames']} frames)")


def _steps(n: int) -> str:
    return f"{n} step" if n == 1 else f"{n} steps"


def check_video_flags(args: argparse.Namespace) -> None:
    """``--seed`` >= 0, ``--fps`` >= 1 and ``--hold`` >= 0, named as the user typed them."""
    from uanet_swarm.scenario import check_seed

    check_seed(args.seed, "--seed")
    if args.fps < 1:
        raise ValueError(f"--fps must be >= 1, got {args.fps}")
    if getattr(args, "hold", 0) < 0:
        raise ValueError(f"--hold must be >= 0, got {args.hold}")
