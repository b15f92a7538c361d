"""Env steps per second with random actions, side by side with MPE2 simple_spread.

    python benchmarks/bench_env.py [--seconds 5] [--batch 64 256 1024]

Prints steps/s for: the default swarm (50 nodes, 1 agent), the same with the FNC-field
observation channel (what ``dvin`` reads), all 50 nodes as agents, MPE's
simple_spread with 3 and 50 agents (package ``mpe2``, the ``[bench]`` extra: ``simple_spread_v4``
from mpe2 1.2, ``simple_spread_v3`` before), and the
batched ``World`` at several batch sizes (world-steps/s, no observations; mid-sized
batches fit the cache best). Resets are included in the env
figures: an episode that ends is reset and the clock keeps running. Issue 2's targets:
>= 5,000 steps/s (default), >= 1,000 (50 agents), >= 100,000 batched world-steps/s.

Last, the FNC field (``connectivity.fnc_field``, what the FNC-field channel, ``fnc-bfs``
and the exhaustive search read) in µs per world, at batch sizes 1, 64 and 256 of the
default swarm after five steps: the compiled path and, as its peer in the same run, the
numpy path it replaces for cells and disk links (the one other link models take).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import time
from types import ModuleType

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the targets say

import numpy as np  # noqa: E402
from pettingzoo import ParallelEnv  # noqa: E402

import uanet_swarm  # noqa: E402
from uanet_swarm import EnvConfig, World, connectivity  # noqa: E402


def parallel_steps_per_second(env: ParallelEnv, seconds: float, masked: bool) -> float:
    """Env steps per second under uniform random actions, drawn inside the timed loop for
    all agents at once (legal moves only when ``masked``), resets included."""
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    n_actions = env.action_space(env.possible_agents[0]).n
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if not env.agents:
            obs, _ = env.reset()
        agents = env.agents
        draw = rng.random((len(agents), n_actions))
        if masked:
            draw *= np.stack([obs[a]["action_mask"] for a in agents])
        actions = dict(zip(agents, draw.argmax(axis=1).tolist()))
        obs, *_ = env.step(actions)
        steps += 1
    return steps / (time.perf_counter() - start)


def world_steps_per_second(batch: int, seconds: float) -> float:
    """Steps of running episodes per second: random legal actions drawn each step (timed),
    episodes that have ended are not counted."""
    cfg = EnvConfig()
    world = World.from_seeds(cfg, range(batch))
    rng = np.random.default_rng(0)
    steps, elapsed = 0, 0.0
    while elapsed < seconds:
        w = world.clone()
        start = time.perf_counter()
        for _ in range(cfg.max_steps):
            steps += int((~w.done).sum())
            legal = rng.random((batch, cfg.n_agents, 9)) * w.action_mask()
            w.step(legal.argmax(axis=2))
        elapsed += time.perf_counter() - start
    return steps / elapsed


def field_us_per_world(batch: int, compiled: bool, repeats: int = 20) -> float:
    """Best time of ``fnc_field`` per world for the agent of ``batch`` default worlds."""
    world = World.from_seeds(EnvConfig(), range(batch))
    for _ in range(5):
        world.step(np.zeros((batch, 1), np.int64))
    others, active = world.node_positions()[:, 1:], world.active[:, 1:]
    g = world.config.grid_size
    if compiled:
        def run() -> None:
            connectivity.fnc_field(others, world.links, g, active)
    else:
        def run() -> None:
            connectivity._field_numpy(others, world.links, g, active, None,
                                      connectivity._integer_reach(others, g))
    run()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return 1e6 * best / batch


def mpe_simple_spread() -> ModuleType | None:
    """MPE2's simple_spread module: ``simple_spread_v4`` from mpe2 1.2, ``_v3`` before."""
    try:
        import mpe2
    except ImportError:
        return None
    for name in ("simple_spread_v4", "simple_spread_v3"):
        if importlib.util.find_spec(f"mpe2.{name}") is not None:  # its own import errors show
            return importlib.import_module(f"mpe2.{name}")
    raise ImportError(f"mpe2 {getattr(mpe2, '__version__', '?')} has no simple_spread_v4 "
                      "or simple_spread_v3")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024],
                        help="batch sizes of the World figure (default: 64 256 1024)")
    args = parser.parse_args()
    rows = [
        ("uanet-swarm default (50 nodes, 1 agent)",
         lambda: parallel_steps_per_second(uanet_swarm.parallel_env(), args.seconds, True)),
        ("uanet-swarm default + FNC-field channel",
         lambda: parallel_steps_per_second(uanet_swarm.parallel_env(fnc_field_channel=True),
                                           args.seconds, True)),
        ("uanet-swarm 50 nodes, 50 agents",
         lambda: parallel_steps_per_second(uanet_swarm.parallel_env(n_agents=50),
                                           args.seconds, True)),
    ]
    spread = mpe_simple_spread()
    if spread is None:
        print("(mpe2 not installed: pip install -e '.[bench]' for the MPE peer)")
    else:
        label = spread.__name__.rsplit(".", 1)[-1]
        rows += [
            (f"mpe2 {label} (3 agents)",
             lambda: parallel_steps_per_second(spread.parallel_env(), args.seconds, False)),
            (f"mpe2 {label} (50 agents)",
             lambda: parallel_steps_per_second(spread.parallel_env(N=50), args.seconds,
                                               False)),
        ]
    for name, run in rows:
        print(f"{name:45s} {run():>12,.0f} steps/s")
    for batch in args.batch:
        rate = world_steps_per_second(batch, args.seconds)
        print(f"{f'batched World, B={batch} (1 agent)':45s} {rate:>12,.0f} world-steps/s")
    for batch in (1, 64, 256):
        fast, peer = field_us_per_world(batch, True), field_us_per_world(batch, False)
        print(f"{f'FNC field, B={batch}: compiled':45s} {fast:>12,.1f} µs/world   "
              f"numpy path {peer:,.1f} µs/world ({peer / fast:.1f}x)")


if __name__ == "__main__":
    main()
