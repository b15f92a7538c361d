"""How much foresight does the oracle's success need? (docs/dvin.md, "foresight")

    python benchmarks/foresight.py [--episodes 200] [--lookahead 0 1 2 4 8 20]

A receding-horizon version of the exhaustive search that knows the true future for only
the next ``L`` steps: each step it plans on the replay's real positions for steps
``t+1..t+L`` and holds every node at its step-``t+L`` cell after that (no forecast), plays
the first move and re-plans. ``L = 0`` sees only the present (like ``fnc-bfs``); ``L`` at
the episode length is the exhaustive method itself. Prints success rate per ``L`` on the
same held-out test episodes, beside the present-only ``fnc-predict`` (a constant-velocity
forecast instead of the truth).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.predictive import first_move
from uanet_swarm import EnvConfig, World
from uanet_swarm.mobility.forecast import forecast


def success_rate(cfg: EnvConfig, seeds: range, lookahead: int | None) -> float:
    """``lookahead=None``: the constant-velocity forecast of ``fnc-predict`` (window 4)."""
    wins = 0
    for seed in seeds:
        world = World.from_seeds(cfg, [seed])
        free = ~world.obstacles[0]
        while not world.done[0]:
            t = world.t
            horizon = cfg.max_steps - t
            if lookahead is None:
                future = forecast(world.trajectories[0, :t + 1], min(horizon, 12),
                                  cfg.grid_size, world.max_speed)
            else:
                seen = world.trajectories[0, t + 1:t + 1 + lookahead]
                last = seen[-1:] if len(seen) else world.trajectories[0, t:t + 1]
                future = np.concatenate([seen, np.repeat(last, horizon - len(seen), axis=0)])
            action = first_move(future, free, world.agent_pos[0, 0], world.links,
                                cfg.threshold)
            world.step(np.array([[action]]))
        wins += bool(world.success[0])
    return wins / len(seeds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="first test-split seed")
    parser.add_argument("--lookahead", type=int, nargs="+", default=[0, 1, 2, 4, 8, 20])
    args = parser.parse_args()
    cfg = EnvConfig(split="test")
    seeds = range(args.seed, args.seed + args.episodes)
    print(f"{args.episodes} test episodes (seeds {seeds.start}..{seeds.stop - 1})")
    for lookahead in [None, *args.lookahead]:
        start = time.perf_counter()
        rate = success_rate(cfg, seeds, lookahead)
        name = "cv forecast (fnc-predict)" if lookahead is None else f"true future, L={lookahead}"
        print(f"{name:28s} success {100 * rate:5.1f} %   ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
