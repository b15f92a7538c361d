"""``uanet-swarm demo``: the main job: the shipped DVIN on a held-out episode.

The policy is the paper's ``dvin`` with its shipped weights (``--policy`` picks any planner,
e.g. ``dvin-tf``, the best one here that does not know the future). It plays one episode
of the test split (never seen in training) on the default swarm; the command writes the
video, with the last frame held for one second, and prints the outcome, the FNC at the
start and after each step, and the decision time.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from policies.base import Policy


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the shipped DVIN on a held-out episode and write a video",
        description="Run the paper's DVIN with its shipped weights on a held-out test "
                    "episode, print outcome, steps, FNC and decision time, and write the "
                    "video (the last frame held for a second).")
    parser.add_argument("--out", type=Path, default=Path("demo.mp4"),
                        help="output video, .mp4 or .gif (default: demo.mp4)")
    parser.add_argument("--policy", default=None,
                        help="registry name, NAME@WEIGHTS or module:Class, options in "
                             "brackets as 'nsga2-rh[horizon=10]' (default: dvin, the "
                             "shipped weights)")
    parser.add_argument("--seed", type=int, default=0, help="test episode seed (default: 0)")
    parser.add_argument("--fps", type=int, default=4, help="frames per second (default: 4)")
    parser.set_defaults(func=run)


def demo_policy() -> Policy:
    """The demo's default: the paper's DVIN with its shipped weights.

    A missing or damaged weights file is an error naming it (``ValueError``), never a
    quiet switch to another planner: the main job says it runs the shipped DVIN.
    """
    from policies.dvin import DEFAULT_WEIGHTS, CheckpointError, DVINPolicy

    try:
        return DVINPolicy()
    except (OSError, CheckpointError) as err:  # the file's errors; a bug shows as itself
        raise ValueError(f"the shipped DVIN weights {DEFAULT_WEIGHTS} could not be loaded "
                         f"({err}); reinstall the package, or pick another planner with "
                         f"--policy (e.g. --policy fnc-bfs)") from err


def run(args: argparse.Namespace) -> int:
    from uanet_swarm.commands.record import check_video_flags, play

    check_video_flags(args)
    policy = args.policy or demo_policy()
    return play({"split": "test"}, policy, args.out, args.seed, args.fps, hold_last=args.fps)
