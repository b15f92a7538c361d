"""Paired comparison of DVIN weight files on the same held-out episodes.

    python benchmarks/paired_weights.py A.safetensors B.safetensors [...]
                                        [--first 100000] [--episodes 2000] [--split test]

Runs each file's run-time policy (``DVINPolicy``: any DVIN checkpoint, ``dvin-tf``'s
included) on episodes ``first .. first + episodes - 1`` (default: the validation seeds of
docs/dvin.md, test-split seeds 100000+, never the 0-1999 of the reported tables), prints
each file's success rate, and for every file after the first the episodes it wins and
loses against the first with an exact McNemar test (two-sided binomial on the
discordant episodes).
"""

from __future__ import annotations

import argparse
import time

import torch

from baselines.harness import mcnemar
from policies.dvin import DVINPolicy
from policies.train import evaluate
from uanet_swarm.config import SPLITS, EnvConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="+", help="DVIN weight files; the first is the base")
    parser.add_argument("--first", type=int, default=100000, help="first episode seed")
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--split", choices=SPLITS, default="test")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.episodes < 1 or args.first < 0:
        parser.error("--episodes must be >= 1 and --first >= 0")
    policies = [DVINPolicy(path, threads=None) for path in args.weights]  # all load first
    torch.set_num_threads(args.threads)
    config = EnvConfig(split=args.split)
    seeds = range(args.first, args.first + args.episodes)
    print(f"{args.split} seeds {seeds.start}..{seeds.stop - 1}")
    results = []
    for path, policy in zip(args.weights, policies, strict=True):
        start = time.perf_counter()
        results.append(evaluate(policy, config, seeds).successes)
        note = " (privileged: reads the replay's future)" if policy.privileged else ""
        print(f"{path}: success {100 * results[-1].mean():.2f} % "
              f"({time.perf_counter() - start:.0f} s){note}", flush=True)
    base = results[0]
    for path, other in zip(args.weights[1:], results[1:], strict=True):
        won, lost, p = mcnemar(other, base)
        print(f"{path} vs {args.weights[0]}: {won} won, {lost} lost (exact McNemar p = {p:.2g})")


if __name__ == "__main__":
    main()
