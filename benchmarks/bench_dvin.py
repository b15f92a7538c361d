"""DVIN decision time per agent-step (batched) and success rate on held-out episodes.

    python benchmarks/bench_dvin.py [--weights W | --time-expanded L] [--episodes 500]
                                    [--threads 2] [--repeats 15]

Decision time is the run-time Algorithm 1 (model input, K value iterations (40 in the
paper's module; with the time-expanded module one per step left, here a whole episode's),
reading ``poss``, the most probable action of the masked Eq. 8, i.e. the argmax of the
masked values: the softmax itself is not computed) for a batch of agent observations; building the
observation (the env's job, including the FNC field when the model reads it) is timed
separately, best of 5 builds for 256 worlds. Success is over test-split seeds
``0..episodes-1``, the episodes ``uanet-swarm compare`` uses.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from policies.dvin import DVINPolicy, TimeExpandedDVINPolicy, observe_for
from policies.train import evaluate
from uanet_swarm.config import EnvConfig
from uanet_swarm.world import World


def decision_ms(policy: DVINPolicy, world: World, batches: tuple[int, ...],
                repeats: int) -> dict[int, float]:
    """Best time per agent-step of each batch size over ``repeats`` rounds; every round
    times every size in turn, so a slow spell of a shared machine hits all sizes alike."""
    obs = observe_for(world, policy.config)[:, 0]
    fnc, mask = world.fnc, world.action_mask()[:, 0]
    threshold = world.config.threshold
    left = np.full(len(obs), world.config.max_steps - world.t)  # a whole episode ahead
    if len(obs) < max(batches):
        raise ValueError(f"the world has {len(obs)} agents, fewer than batch {max(batches)}")
    best = dict.fromkeys(batches, float("inf"))
    for b in batches:
        policy.decide(obs[:b], fnc[:b], threshold, mask[:b], left[:b])  # warm-up
    for _ in range(repeats):
        for b in batches:
            start = time.perf_counter()
            policy.decide(obs[:b], fnc[:b], threshold, mask[:b], left[:b])
            best[b] = min(best[b], 1e3 * (time.perf_counter() - start) / b)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="DVIN weights (default: shipped)")
    parser.add_argument("--time-expanded", type=int, metavar="L", default=None,
                        help="the time-expanded prior (dvin-te) with L look-ahead steps "
                             "instead of weights")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    policy: DVINPolicy
    if args.time_expanded is not None:
        policy = TimeExpandedDVINPolicy(args.time_expanded, threads=None)
    else:
        policy = DVINPolicy(args.weights, threads=None)
    config = EnvConfig(split="test")
    print(f"DVIN {policy.config}")
    print(f"scenario: grid {config.grid_size}, {config.n_nodes} nodes, mobility "
          f"{config.mobility!r}, threshold {config.threshold}, torch threads {args.threads}")

    world = World.from_seeds(config, range(256))
    observe_for(world, policy.config)  # warm-up: loads the compiled FNC-field kernel
    obs_ms = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        observe_for(world, policy.config)
        obs_ms = min(obs_ms, 1e3 * (time.perf_counter() - start) / world.batch_size)
    for batch, ms in decision_ms(policy, world, (1, 16, 64, 256), args.repeats).items():
        print(f"decision, batch {batch:4d} agent-steps: {ms:7.3f} ms per agent-step")
    print(f"observation building (env side):  {obs_ms:7.3f} ms per agent-step")

    start = time.perf_counter()
    ev = evaluate(policy, config, range(args.episodes))
    seconds = time.perf_counter() - start
    print(f"held-out test episodes 0..{args.episodes - 1}: success {100 * ev.success_rate:.1f}% "
          f"mean steps {ev.mean_steps:.2f} mean reward {ev.mean_reward:.3f} outcomes "
          f"{dict(sorted(ev.outcomes.items()))} ({seconds:.1f} s, "
          f"{1e3 * seconds / args.episodes / max(ev.mean_steps, 1):.2f} ms per step incl. env)")


if __name__ == "__main__":
    main()
