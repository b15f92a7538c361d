"""Write docs/img/frame.png: the README's picture of a default episode, mid-way.

The demo's policy (as ``uanet-swarm demo`` picks it) plays the demo's held-out
episode (test split, seed 0, default settings); the frame half-way through the episode is
saved. Run from the repository root::

    python docs/img/make_frame.py [--seed 0] [--out docs/img/frame.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v3 as iio

from uanet_swarm.commands.demo import demo_policy
from uanet_swarm.env import UanetParallelEnv
from uanet_swarm.render import Renderer
from uanet_swarm.video import play_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="test episode seed (default: 0)")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("frame.png"))
    args = parser.parse_args()

    policy = demo_policy()
    env = UanetParallelEnv(split="test")
    renderer = Renderer(env.config)
    frames = [renderer.draw(env.world, 0, env.episode, caption=f"policy {policy.name}")
              for _ in play_episode(env, policy, args.seed)]
    middle = len(frames) // 2
    iio.imwrite(args.out, frames[middle])
    print(f"{args.out}: step {middle} of {len(frames) - 1}, policy {policy.name}, "
          f"outcome {env.world.outcome()[0]}")


if __name__ == "__main__":
    main()
