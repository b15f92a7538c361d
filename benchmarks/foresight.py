"""How much foresight does the oracle's success need? (docs/dvin.md, "foresight")

    python benchmarks/foresight.py [--episodes 200] [--lookahead 0 1 2 4 8 20]
                                   [--current-flights] [--mobility synthetic]

A receding-horizon version of the exhaustive search that knows the true future for only
the next ``L`` steps: each step it plans on the replay's real positions for steps
``t+1..t+L`` and holds every node at its step-``t+L`` cell after that (no forecast), plays
the first move and re-plans. ``L = 0`` sees only the present (like ``fnc-bfs``); ``L`` at
the episode length is the exhaustive method itself. Prints success rate per ``L`` on the
same held-out test episodes, beside the present-only ``fnc-predict`` (a constant-velocity
forecast instead of the truth). ``--current-flights`` adds the ceiling of any forecast of
the nodes from what they are doing now: the true future of every slot's current flight to
the episode's end, but a slot handed over to a new flight is held where its old flight
was (which flight comes next, and where, is not in the present).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.predictive import first_move
from uanet_swarm import EnvConfig, World
from uanet_swarm.mobility.forecast import forecast


def current_flights(world: World, t: int) -> np.ndarray:
    """``(H, m, 2)``: the true cells of every slot's flight after step ``t``, each slot held
    at its last cell before its next handover (world 0)."""
    seen = world.trajectories[0, t:].copy()  # row 0: now
    handed = np.cumsum(world.episodes[0].mobility.handover[t + 1:], axis=0) > 0
    for h in range(1, len(seen)):
        seen[h] = np.where(handed[h - 1][:, None], seen[h - 1], seen[h])
    return seen[1:]


def success_rate(cfg: EnvConfig, seeds: range, lookahead: int | str | None) -> float:
    """``lookahead=None``: the constant-velocity forecast of ``fnc-predict`` (window 4);
    ``"flights"``: :func:`current_flights`."""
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
            elif lookahead == "flights":
                future = current_flights(world, t)
            else:
                assert isinstance(lookahead, int)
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
    parser.add_argument("--current-flights", action="store_true",
                        help="add the row: true future of the current flights, no handovers")
    parser.add_argument("--mobility", default="paris",
                        help="EnvConfig.mobility: paris (default), synthetic or a file")
    args = parser.parse_args()
    cfg = EnvConfig(split="test", mobility=args.mobility)
    seeds = range(args.seed, args.seed + args.episodes)
    print(f"{args.episodes} test episodes (seeds {seeds.start}..{seeds.stop - 1}), "
          f"mobility {args.mobility}")
    rows = [None, *args.lookahead] + (["flights"] if args.current_flights else [])
    for lookahead in rows:
        start = time.perf_counter()
        rate = success_rate(cfg, seeds, lookahead)
        name = {None: "cv forecast (fnc-predict)",
                "flights": "current flights, no handover"}.get(lookahead,
                                                              f"true future, L={lookahead}")
        print(f"{name:28s} success {100 * rate:5.1f} %   ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
