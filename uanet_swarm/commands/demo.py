"""``uanet-swarm demo``: the main job: the best available policy on a held-out episode.

The best available policy is ``dvin`` when its shipped weights exist, else the ``fnc-bfs``
heuristic, else ``random``. It plays one episode of the test split (never seen in
training) on the default swarm; the command writes the video and prints the outcome,
FNC per step and decision time.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from policies.base import Policy

#: Tried in order by :func:`best_available_policy`.
PREFERENCE = ("dvin", "fnc-bfs", "random")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo", help="run the best available policy on a held-out episode and write a video")
    parser.add_argument("--out", type=Path, default=Path("demo.mp4"),
                        help="output video, .mp4 or .gif (default: demo.mp4)")
    parser.add_argument("--policy", default=None,
                        help=f"registry name or module:Class (default: the first available "
                             f"of {', '.join(PREFERENCE)})")
    parser.add_argument("--seed", type=int, default=0, help="test episode seed (default: 0)")
    parser.add_argument("--fps", type=int, default=4, help="frames per second (default: 4)")
    parser.set_defaults(func=run)


def best_available_policy() -> Policy:
    """The first policy of :data:`PREFERENCE` that can be built here, built.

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
    from uanet_swarm.commands.record import print_summary
    from uanet_swarm.video import record_episode

    policy = args.policy or best_available_policy()
    summary = record_episode({"split": "test"}, policy, args.out, seed=args.seed, fps=args.fps,
                             hold_last=args.fps)
    print_summary(summary)
    return 0
