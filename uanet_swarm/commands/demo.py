"""``uanet-swarm demo``: the main job: the shipped DVIN on a held-out episode.

The policy is the paper's ``dvin`` with its shipped weights; if those cannot be loaded, the
``fnc-bfs`` heuristic, else ``random`` (``--policy`` picks any planner, e.g. ``dvin-tf``,
the best one here that does not know the future). It plays one episode of the test split
(never seen in training) on the default swarm; the command writes the video, with the
last frame held for one second, and prints the outcome, FNC per step and decision time.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from policies.base import Policy

#: Tried in order by :func:`demo_policy`.
PREFERENCE = ("dvin", "fnc-bfs", "random")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the shipped DVIN on a held-out episode and write a video",
        description="Run the paper's DVIN with its shipped weights (or the first of "
                    f"{', '.join(PREFERENCE[1:])} that can be built, if they cannot be "
                    "loaded) on a held-out test episode, print outcome, steps, FNC and "
                    "decision time, and write the video (the last frame held for a second).")
    parser.add_argument("--out", type=Path, default=Path("demo.mp4"),
                        help="output video, .mp4 or .gif (default: demo.mp4)")
    parser.add_argument("--policy", default=None,
                        help=f"registry name or module:Class (default: the first available "
                             f"of {', '.join(PREFERENCE)})")
    parser.add_argument("--seed", type=int, default=0, help="test episode seed (default: 0)")
    parser.add_argument("--fps", type=int, default=4, help="frames per second (default: 4)")
    parser.set_defaults(func=run)


def demo_policy() -> Policy:
    """The demo's default: the first policy of :data:`PREFERENCE` that can be built here.

    ``dvin`` counts only with its shipped weights; the others need ``baselines.heuristics``.
    Raises ``ValueError`` naming why each failed when none can.
    """
    from policies.registry import make_policy

    reasons = []
    for name in PREFERENCE:
        if name == "dvin":
            try:
                weights = Path(importlib.import_module("policies.dvin").DEFAULT_WEIGHTS)
            except (ImportError, AttributeError) as err:
                reasons.append(f"dvin: {err}")
                continue
            if not weights.is_file():
                reasons.append(f"dvin: no shipped weights at {weights}")
                continue
        try:
            return make_policy(name)
        except Exception as err:  # a half-written planner module may raise anything
            reasons.append(f"{name}: {err}")
    raise ValueError("no policy available: " + "; ".join(reasons))


def run(args: argparse.Namespace) -> int:
    from uanet_swarm.commands.record import check_video_flags, print_summary
    from uanet_swarm.video import record_episode

    check_video_flags(args)
    policy = args.policy or demo_policy()
    summary = record_episode({"split": "test"}, policy, args.out, seed=args.seed, fps=args.fps,
                             hold_last=args.fps)
    print_summary(summary)
    return 0
